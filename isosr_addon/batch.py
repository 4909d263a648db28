"""Frame-range renders: which frames are still to do, how they split into chunks, and one loop that renders and
writes a run of frames. The sequential CLI and the Dask workers (cluster.py) run the same `render_frames`.

A frame is done when all its files exist (NNNN.exr, then NNNN.png; each written atomically), so a frame that was
interrupted between the two is rendered again.
"""
from __future__ import annotations

import math
import os
import threading
import time
from dataclasses import dataclass

from .atomic import temp_path
from .cancel import sigint_deferred
from .errors import IsoSRError
from .exr import DEFAULT_CODEC
from .gbuffer import frame_name, write_frame

FRAME_FILES = ("exr", "png")


@dataclass(frozen=True)
class RenderJobSpec:
    """Everything a render of frames needs, picklable for a Dask worker: the volume file (grid, inside), the
    isovalue, the whole camera path (Camera.to_dict entries; frame numbers from start_frame), the settings, the
    output folder, the EXR passes (None: all) and their precision."""

    volume: str
    grid: str | None
    inside: str | None
    iso: float
    cameras: tuple
    start_frame: int
    settings: object            # pipeline.SRSettings
    out: str
    passes: tuple | None = None
    skip_done: bool = True      # frames whose files all exist are kept (a retried or resumed chunk)
    precision: str = "half"     # EXR channels (passes.exr_dtype)
    codec: str = DEFAULT_CODEC  # EXR compression (exr.EXR_CODECS)
    scene: object = None        # scene.SceneSpec: more isosurfaces, cut-aways, a colour field (None: none)

    def build_scene(self, volume):
        """The scene this job renders, of `volume` (spec.volume loaded)."""
        from .scene import SceneSpec

        return (self.scene or SceneSpec()).build(volume, self.iso, self.settings.shading.color, self.volume)

    def index(self, frame: int) -> int:
        return frame - self.start_frame


def frame_files(out: str, frame: int) -> list[str]:
    return [os.path.join(out, frame_name(frame, e)) for e in FRAME_FILES]


def is_done(out: str, frame: int) -> bool:
    return all(os.path.exists(p) for p in frame_files(out, frame))


def plan_chunks(frames: list[int], chunk: int, origin: int | None = None) -> list[list[int]]:
    """Frames (ascending) in chunks of at most `chunk` consecutive frames, cut at origin + k * chunk (default
    origin: the first frame; give the path's first frame so chunks line up with its restarts); a gap (frames
    already done) also starts a new chunk."""
    if chunk < 1:
        raise IsoSRError(f"--chunk must be at least 1 frame, got {chunk}")
    origin = frames[0] if origin is None and frames else origin
    runs: list[list[int]] = []
    for f in frames:
        if runs and f == runs[-1][-1] + 1 and (f - origin) % chunk:
            runs[-1].append(f)
        else:
            runs.append([f])
    return runs


def default_chunk(frames: int, workers: int, warmup: int) -> int:
    """Chunk length for `frames` frames on `workers` workers: about a whole number of chunks per worker (the last
    round keeps the workers busy), each at least 4 x warmup frames long (the warm-up re-renders <= 25% extra)."""
    shortest = max(4 * warmup, 4)
    per_worker = max(1, frames // (workers * shortest))
    return max(1, math.ceil(frames / (workers * per_worker)))


def remove_stale_temps(out: str, frames) -> int:
    """Remove temporary files that a killed writer left for these frames (atomic.temp_path names); only call
    when no writer of these frames is running. Returns how many were removed."""
    if not os.path.isdir(out):
        return 0
    prefixes = tuple(os.path.basename(temp_path(p)).split(".tmp")[0] + ".tmp"
                     for f in frames for p in frame_files(out, f))
    removed = 0
    for name in os.listdir(out):
        if name.startswith(prefixes):
            os.remove(os.path.join(out, name))
            removed += 1
    return removed


def write_whole(out: str, n: int, write) -> float:
    """Run write(), which writes frame n's files into out (each atomically); on any error or Ctrl-C in between,
    none of them stays, so a frame on disk is always whole. Returns the seconds it took."""
    t0 = time.perf_counter()
    try:
        write()
    except BaseException:
        for p in frame_files(out, n):
            if os.path.exists(p):
                os.remove(p)
        raise
    return time.perf_counter() - t0


def write_whole_frame(frame, out: str, n: int, passes=None, precision: str = "half", codec: str = DEFAULT_CODEC
                      ) -> float:
    """Write a rendered frame (pipeline.Frame) as out/NNNN.exr and NNNN.png (write_whole; passes, precision,
    codec as gbuffer.write_frame takes them). Returns the seconds it took."""
    return write_whole(out, n, lambda: write_frame(frame.gbuffer, out, n, preview=True, combined=frame.combined,
                                                   passes=passes, precision=precision, codec=codec))


class FrameWriter:
    """Writes each frame in a background thread while the next one renders, one frame in flight at most (the
    EXR and PNG encoders release the GIL for much of their work): write(n, frame, waited) in that thread,
    waited the seconds submit() waited for the frame before. The frame's error, if any, comes back in the
    caller's thread at the next submit() or at finish(), else on_written(n, frame) there; a Ctrl-C in the
    caller never reaches the writer, so the frame in flight is finished whole."""

    def __init__(self, write, on_written):
        self.write, self.on_written = write, on_written
        self._thread, self._outcome = None, None

    def _run(self, n, frame, waited):
        try:
            self.write(n, frame, waited)
            self._outcome = (n, frame, None)
        except BaseException as exc:  # noqa: BLE001 - handed to the caller's thread
            self._outcome = (n, frame, exc)

    def submit(self, n: int, frame) -> None:
        t0 = time.perf_counter()
        self.finish()
        thread = threading.Thread(target=self._run, args=(n, frame, time.perf_counter() - t0),
                                  name=f"isosr-writer-{n}")
        with sigint_deferred():   # a Ctrl-C now comes after the thread is started and kept, so finish() joins it
            thread.start()
            self._thread = thread

    def finish(self) -> None:
        """Wait for the frame in flight, then report it. A Ctrl-C meanwhile waits too: the frame ends whole and
        is reported first (a Thread.join() interrupted on Python 3.11 may return before the thread ends)."""
        if self._thread is None:
            return
        with sigint_deferred():   # a frame on disk is always in the timings the caller keeps
            self._thread.join()
            self._thread = None
            n, frame, exc = self._outcome
            self._outcome = None
            if exc is None:
                self.on_written(n, frame)
        if exc is not None:
            raise exc


def render_frames(renderer, spec: RenderJobSpec, frames: list[int], on_frame=None, cancelled=None) -> list[dict]:
    """Render and write `frames` (ascending) with `renderer` (an SRRenderer over spec's path); the recurrence
    warms up by itself where a run starts mid-path, and frame N is written (FrameWriter) while N+1 renders.
    Returns each written frame's timings (a dict with its `frame`); on_frame(timings) after each is written, in
    order; cancelled() is asked before each frame and stops the run between frames."""
    timings = []

    def written(n, frame):
        timings.append(dict(frame=n, camera_cut=frame.cut, **{s: round(v, 6) for s, v in frame.timings.items()}))
        if on_frame is not None:
            on_frame(timings[-1])

    def write(n, frame, waited):
        frame.timings["write"] = write_whole_frame(frame, spec.out, n, spec.passes, spec.precision, spec.codec)
        frame.timings["write_wait"] = waited

    writer = FrameWriter(write, written)
    try:
        for n in frames:
            if cancelled is not None and cancelled():
                break
            if spec.skip_done and is_done(spec.out, n):
                continue
            # the Vector pass (and the world positions it needs) only when it is written
            vector = None if spec.passes is None else "Vector" in spec.passes
            writer.submit(n, renderer.render(spec.index(n), vector=vector))
    finally:   # the frame in flight is written whole, also on Ctrl-C or an error
        writer.finish()
    return timings
