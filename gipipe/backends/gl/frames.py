"""The frame skeleton of the moderngl backends, which all draw on the shared G-buffer: ``raster``,
``ssao``, ``ssdo``, ``hbao`` (through `gipipe.backends.gl.screen_space.ScreenSpaceBackend`),
``gtao`` and ``probes``.

`GLBackend.frames_result` runs, per warm-up and timed frame (`Backend.run_frames`): the frame's
render targets, the G-buffer (`gipipe.backends.gl.gbuffer.render_gbuffer`) and, when the pass
graph's schedule (`Backend.schedule`) has the ``direct`` pass, the direct light
(`gipipe.backends.gl.lighting.shade_direct`, with the backend's `GLBackend.direct_settings`);
then the backend's ``body(frame, read)`` draws its own passes on them (a `Frame`), and
everything the frame holds is released after it. A backend writes only its passes; which of the
shared ones run is the schedule's to say (``raster``'s body only reads the last frame back).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, ClassVar

from gipipe.backends.base import Backend, RenderResult
from gipipe.backends.gl import blur as filters
from gipipe.backends.gl.context import PassTimer, get_context
from gipipe.backends.gl.gbuffer import render_gbuffer
from gipipe.backends.gl.lighting import ShadowSettings, shade_direct


@dataclass
class Frame:
    """One frame, as `GLBackend.frames_result` hands it to a backend's ``body``: the pooled
    render ``targets`` (`gipipe.backends.gl.blur.Targets`), the ``gbuffer``, the raster pass'
    ``lighting`` (None when the schedule has no ``direct`` pass), the ``schedule`` (pass names)
    and the ``timer``. `keep` registers what else the body allocates (SSDO's second layer,
    GTAO's framebuffers) to be released after the frame."""

    targets: filters.Targets
    gbuffer: object
    lighting: object | None
    schedule: tuple[str, ...]
    timer: object
    kept: list = field(default_factory=list)

    def keep(self, resource):
        """Release ``resource`` (anything with ``release()``) after the frame; returns it."""
        self.kept.append(resource)
        return resource

    def geometry(self, downsampling: int):
        """(position, normal) textures the AO pass reads: the G-buffer's, or with
        ``downsampling`` > 0 the downsample pass' (timed as ``downsample``)."""
        if not downsampling:
            return self.gbuffer.position, self.gbuffer.normal
        with self.timer("downsample"):
            low = filters.downsample_gbuffer(self.targets, self.gbuffer, downsampling)
        return low.position, low.normal

    def release(self) -> None:
        self.targets.release()
        if self.lighting is not None:
            self.lighting.release()
        for resource in reversed(self.kept):
            resource.release()
        self.gbuffer.release()


class GLBackend(Backend):
    """A backend drawn in moderngl on the shared G-buffer, frame by frame (`frames_result`)."""

    shading: ClassVar[str] = "diffuse"     # the raster pass' Lambertian shading

    def check_available(self) -> None:
        get_context()

    def direct_settings(self, settings) -> ShadowSettings | None:
        """The shadow settings (`gipipe.backends.gl.lighting.ShadowSettings`) the frame's direct
        light is drawn with: None, `shade_direct`'s defaults; raster returns its own."""
        return None

    def frames_result(self, scene, settings, plan, body: Callable[[Frame, bool], tuple],
                      camera=None) -> RenderResult:
        """The frame skeleton (module doc): per warm-up and timed frame the targets, the
        G-buffer of ``scene`` through ``camera`` (default ``scene.camera``) and, when the
        schedule has the ``direct`` pass, the direct light; then ``body(frame, read) ->
        (aovs, log)`` draws the backend's passes (``read``: the last frame, whose AOVs
        ({name: (h, w[, c]) array}) become the result's); everything is released after the
        frame. The result holds the last frame's AOVs and log, the timed frames' per-pass
        medians and the timer's notes (e.g. the shadow maps rendered or reused)."""
        run = self.schedule(scene, settings, plan)

        def render_frame(timer, read: bool):
            frame = Frame(filters.Targets(), render_gbuffer(scene, camera, timer=timer), None,
                          run, timer)
            try:
                if "direct" in run:
                    frame.lighting = shade_direct(scene, frame.gbuffer,
                                                  self.direct_settings(settings), timer)
                return body(frame, read)
            finally:
                frame.release()

        timer = PassTimer(get_context())
        aovs, log = self.run_frames(settings, timer, render_frame)
        result = RenderResult(self.name, "", settings, timings_ms=timer.ms, clock=timer.clock)
        result.metadata.update(timer.notes)
        for name, data in aovs.items():
            result.add(name, data)
        result.log.extend(log)
        return result
