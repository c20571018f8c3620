"""onnxscript 0.7's pattern rewriting in time linear in the graph, with the same rewrites.

`optimize_for_ort` (passes/fuse_ort_kernels.py) applies ~25 rewrite sweeps, each trying every rule
at every node. Two costs grew with the graph: a rule with several output nodes (SlicesSplit) made
`SimplePatternMatcher.match` index every node of the graph by op type on every call (a graph scan per
node per sweep), and every rule went through the whole matcher at every node only to find the node's
op is not the pattern's.

`linear_pattern_matching` replaces, for the duration of the block, `RewriteRule.try_rewrite` by one
that returns "no rewrite" at once where the node's op type or domain is not that of the rule's first
output node, and the multi-output `match` by one that finds upstream's first match (the same
candidates, tried in the same order) from the uses of the values the match has bound instead of a
scan. The rule's check then runs on that match exactly as before. Patterns with an output node of
any op, rules with another matcher or match method, traced (debug) matching and an onnxscript without
these internals run upstream's code unchanged. passes/fuse_ort_kernels_test.py compares both (the
same bytes). The matcher in detail and the profile: docs/design-notes.md, *Compile time of the ORT
fusions (issue 34)*.
"""

from __future__ import annotations

import contextlib
import itertools

import onnx_ir as ir


class _Positions:
    """Node -> position in its graph, for the rewrite sweeps in progress (one table per graph)."""

    def __init__(self):
        self.active: dict[int, dict[ir.Node, int]] = {}  # id(graph) -> positions (inside a sweep)

    def of(self, graph, nodes: list[ir.Node]) -> list[ir.Node]:
        """`nodes` (all in `graph`) in graph order."""
        if len(nodes) < 2:
            return nodes
        table = self.active.get(id(graph))
        if table is None or any(n not in table for n in nodes):
            table = {n: i for i, n in enumerate(graph)}
            if id(graph) in self.active:
                self.active[id(graph)] = table
        return sorted((n for n in nodes if n in table), key=table.__getitem__)


_POSITIONS = _Positions()


def _plain_var(pattern_value, _pattern_ir):
    """The name of a pattern input that is a plain variable (bound to the node's input by name before
    anything else is checked), else None."""
    return pattern_value.name if type(pattern_value) in (_pattern_ir.ValuePattern, _pattern_ir.Var) else None


def _linear_match(original):
    from onnxscript.rewriter import _basics, _pattern_ir  # late: private modules (see linear_pattern_matching)

    def match(self, model, graph_or_function, node, *, verbose=0, remove_nodes=True, tracer=None):
        pattern = self.pattern
        outputs = pattern.output_nodes
        if pattern.has_single_output_node or tracer is not None or any(pn.op_identifier() is None for pn in outputs):
            return original(self, model, graph_or_function, node, verbose=verbose, remove_nodes=remove_nodes,
                            tracer=tracer)
        self._tracer = tracer
        graph = graph_or_function if isinstance(graph_or_function, ir.Graph) else graph_or_function.graph
        self._graph = graph
        domain, op_type, _ = outputs[0].op_identifier()
        if node.op_type != op_type or node.domain != domain:
            return _basics.MatchResult().fail("OpType mismatch at the first output node.")
        scanned: dict[tuple, list[ir.Node]] = {}

        def scan(op_id):  # upstream's candidates for one position: that op's nodes, graph order
            if not scanned:
                for n in graph_or_function:
                    scanned.setdefault(n.op_identifier(), []).append(n)
            return scanned.get(op_id, [])

        def attempt(prefix):  # upstream's _multi_match of a (partial) combination, from a fresh match
            self._init_match(verbose)
            for pattern_node, candidate in zip(outputs, prefix):
                if not self._match_node(pattern_node, candidate):
                    return self._match
            return None

        def candidates(position):
            pattern_node = outputs[position]
            op_id = pattern_node.op_identifier()
            try:
                bindings = self._match.bindings
            except ValueError:  # inside an alternative (cannot happen after whole nodes matched): no filter
                return scan(op_id)
            for index, pattern_input in enumerate(pattern_node.inputs):
                name = _plain_var(pattern_input, _pattern_ir) if pattern_input is not None else None
                value = bindings.get(name) if name is not None else None
                if value is None:
                    continue
                found = [use.node for use in value.uses()
                         if use.idx == index and use.node.graph is graph and use.node.op_identifier() == op_id]
                return _POSITIONS.of(graph_or_function, list(dict.fromkeys(found)))
            return scan(op_id)

        last = None

        def search(prefix):
            nonlocal last
            failed = attempt(prefix)
            if failed is not None:
                last = failed
                return None
            if len(prefix) == len(outputs):
                self._init_match(verbose)
                result = self._multi_match(prefix, check_removable=remove_nodes)
                if result:
                    return result
                last = result
                return None
            for candidate in candidates(len(prefix)):  # listed from the prefix's bindings, before any is tried
                found = search((*prefix, candidate))
                if found is not None:
                    return found
            return None

        found = search((node,))
        if found is not None:
            return found
        return last if last is not None else _basics.MatchResult().fail("No match found.")

    match._qvla_linear = True
    return match


def _first_op(rule, _matcher, _rewrite_rule):
    """(op_type, domain) a node must have for `rule` to match at it (its pattern's first output node),
    or None where that is not known before matching (any op, another matcher or match method)."""
    cached = getattr(rule, "_qvla_first_op", False)
    if cached is not False:
        return cached
    first = None
    pattern = getattr(rule, "_target_pattern", None)
    if (type(getattr(rule, "_matcher", None)) is _matcher.SimplePatternMatcher and pattern is not None
            and type(rule).match is _rewrite_rule.Pattern.match and pattern.output_nodes
            and pattern.output_nodes[0].op_identifier() is not None):
        domain, op_type, _ = pattern.output_nodes[0].op_identifier()
        first = (op_type, domain)
    try:
        rule._qvla_first_op = first
    except AttributeError:  # a rule with __slots__: not cached
        pass
    return first


def _dispatching_try_rewrite(original):
    from onnxscript.rewriter import _matcher, _rewrite_rule  # late: private modules (see linear_pattern_matching)

    def try_rewrite(self, model, graph_or_function, node, *, verbose=None, tracer=None):
        if tracer is None:
            first = _first_op(self, _matcher, _rewrite_rule)
            if first is not None and (node.op_type, node.domain) != first:
                return None  # its matcher fails at the first node: OpType/Domain mismatch
        return original(self, model, graph_or_function, node, verbose=verbose, tracer=tracer)

    return try_rewrite


@contextlib.contextmanager
def linear_pattern_matching():
    """Inside the block, onnxscript's pattern rewriting is the linear one (module docstring)."""
    try:  # private modules: a release without them runs onnxscript's own matcher
        from onnxscript.rewriter import _matcher, _rewrite_rule
    except ImportError:
        yield
        return
    matcher = getattr(_matcher, "SimplePatternMatcher", None)
    rule_set = getattr(_rewrite_rule, "RewriteRuleSet", None)
    rule = getattr(_rewrite_rule, "RewriteRule", None)
    needed = (getattr(matcher, "match", None), getattr(matcher, "_multi_match", None),
              getattr(matcher, "_match_node", None), getattr(matcher, "_init_match", None),
              getattr(rule_set, "_apply_to_graph_or_function", None), getattr(rule, "try_rewrite", None),
              getattr(getattr(_rewrite_rule, "Pattern", None), "match", None))
    if any(f is None for f in needed) or getattr(matcher.match, "_qvla_linear", False):
        yield
        return
    original_match, original_apply = matcher.match, rule_set._apply_to_graph_or_function
    original_try = rule.try_rewrite

    def apply(self, model, graph_or_function, *args, **kwargs):
        key = id(graph_or_function)
        outer = _POSITIONS.active.get(key)
        _POSITIONS.active[key] = {}  # built on first use, in this sweep
        try:
            return original_apply(self, model, graph_or_function, *args, **kwargs)
        finally:
            if outer is None:
                _POSITIONS.active.pop(key, None)
            else:
                _POSITIONS.active[key] = outer

    matcher.match = _linear_match(original_match)
    rule_set._apply_to_graph_or_function = apply
    rule.try_rewrite = _dispatching_try_rewrite(original_try)
    try:
        yield
    finally:
        matcher.match = original_match
        rule_set._apply_to_graph_or_function = original_apply
        rule.try_rewrite = original_try
