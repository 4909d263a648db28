"""Rendered viewport shading: the image of each redraw, as a pure function of the scene and the view's camera.

While the view moves, each redraw ray-casts the LR passes and runs the fast network (one frame, the cheapest
image); once it rests (the same camera twice), each redraw adds one jittered AO sub-frame on the exact full-size
geometry (`sr="ao"`: the bilateral-filtered accumulation of pipeline.AOStrategy), converging after factor^2
redraws, when `refined` says no more redraws are needed. Blender's engine (operators/engine.py view_draw) draws
the image with the gpu module; that layer cannot run in background mode and stays thin.
"""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np

from .camera import Camera
from .pipeline import SRRenderer, SRSettings


class ViewportPreview:
    """Images for successive redraws of one scene. moving / resting: the settings of each phase (the shading
    is taken from `moving`)."""

    # moving: the cheapest image, no AO rays (the network's own AO); at rest AO converges on the exact geometry
    def __init__(self, scene, moving: SRSettings = SRSettings(model="fast", temporal=False, network_ao="inferred",
                                                        network_geometry="network"),
                 resting: SRSettings | None = None):
        self.scene, self.moving = scene, moving
        self.resting = resting or replace(moving, sr="ao", ao_upscale="bilateral", temporal=True, upscale=None)
        self._key = None
        self._rest = None        # [SRRenderer over the resting camera repeated, next index]
        self._last = None
        self.refined = False

    @property
    def phases(self) -> int:
        """Redraws of a resting view until every pixel holds its own AO sample."""
        return self.resting.factor ** 2

    def image(self, camera: Camera) -> np.ndarray:
        """(H, W, 4) float32 premultiplied linear RGBA (shading.Shading's Combined) of this redraw."""
        key = json.dumps(camera.to_dict(), sort_keys=True)
        if key != self._key:   # the view moved: a fresh fast frame, the refinement starts over
            self._key, self._rest, self.refined = key, None, False
            return SRRenderer(self.scene, None, [camera], self.moving).render(0, vector=False).combined
        if self.refined:
            return self._last
        if self._rest is None:
            self._rest = [SRRenderer(self.scene, None, [camera] * self.phases, self.resting), 0]
        rend, i = self._rest
        self._last = rend.render(i, vector=False).combined
        self._rest[1] = i + 1
        self.refined = i + 1 >= self.phases
        return self._last
