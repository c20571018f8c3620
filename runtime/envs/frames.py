"""Frames a step may reuse: what both envs share for ``render_images``.

Rendering is most of a step's cost and never touches the physics, so the evaluation loop sets
``render_images = False`` for the steps whose observation no policy reads; such a step returns the
previous frames. Observations hold copies of the frames: an observation a caller modifies must not change the
next one (gymnasium's environment checker warns when two steps' observations share an object).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


class ReusableFrames:
    """Mixin for a gymnasium env whose observations carry camera frames."""

    render_images: bool = True
    _last_frames: dict[str, np.ndarray] | None = None

    def _frames(self, render: Callable[[], dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
        """``render()``'s frames, or the previous ones when ``render_images`` is off; copies either
        way, so a caller writing into one observation never changes a later one."""
        if self.render_images or self._last_frames is None:
            self._last_frames = render()
        return {k: v.copy() for k, v in self._last_frames.items()}

    def _forget_frames(self) -> None:
        """A new episode renders its own first frames."""
        self.render_images, self._last_frames = True, None

    def _last_image(self) -> np.ndarray | None:
        return None if self._last_frames is None else self._last_frames["image"].copy()
