"""Chunked animation renders on Dask (`dask.distributed`, the optional `cluster` extra): each chunk of frames is one
task that warms the recurrence up before its first frame (SRRenderer does) and writes its frames into the shared
output folder (batch.render_frames: atomic files, frames already whole are kept, so a retried chunk resumes).

- `local[:N]` starts a LocalCluster of N worker processes (default: one per core), 1 thread each, with numba's and
  onnxruntime's threads set to cores / N; `tcp://HOST:PORT` joins a running scheduler (its workers must see the
  volume and the output folder under the same paths).
- A worker process that dies mid-chunk: Dask runs the task again on a live worker, which skips the frames the dead
  one finished; the dead writer's temporary files are removed at the end. No partial frame is ever visible.
- Ctrl-C: a cancel event stops every chunk at its next frame boundary, then the tasks are cancelled; only whole
  frames remain.
- Per worker process the volume is loaded once (cached on the file's path, mtime, grid) and the onnxruntime
  session is shared (sr.OnnxNetwork.shared), whatever the number of chunks it renders.
"""
from __future__ import annotations

import logging
import os
import threading
import uuid
from dataclasses import replace

from .batch import RenderJobSpec, default_chunk, plan_chunks, remove_stale_temps, render_frames
from .errors import IsoSRError

_WORKER: dict = {"loads": 0}   # per worker process: the loaded volume and the cameras of the current run


def import_distributed():
    try:
        import distributed
    except ImportError:
        raise IsoSRError("--cluster needs Dask's distributed scheduler: pip install 'dask[distributed]' "
                         "(or the project's extra: pip install '.[cluster]')") from None
    return distributed


def parse_cluster(text: str) -> tuple[str, int | str]:
    """'local' -> ('local', cores), 'local:N' -> ('local', N), 'tcp://HOST:PORT' -> ('tcp', the address)."""
    if text == "local":
        return "local", max(1, os.cpu_count() or 1)
    if text.startswith("local:"):
        try:
            n = int(text[6:])
        except ValueError:
            n = 0
        if not 1 <= n <= 256:
            raise IsoSRError(f"--cluster local:N needs N from 1 to 256 worker processes, got {text!r}")
        return "local", n
    if text.startswith("tcp://") and ":" in text[6:]:
        return "tcp", text
    raise IsoSRError(f"--cluster must be local, local:N or tcp://HOST:PORT (a Dask scheduler), got {text!r}")


def dask_setup(worker) -> None:
    """Preload of the local workers (in their main thread): Ctrl-C in the terminal reaches the whole process
    group, and the client alone handles it (stopping chunks between frames), so the workers ignore it; their
    heap keeps a frame's memory for the next (heap.py)."""
    import signal

    from .heap import keep_frame_memory

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    keep_frame_memory()   # as the CLI's process


def _worker_inputs(spec: RenderJobSpec, run_id: str):
    """This worker's scene (its volume loaded once per file version) and the run's cameras (built once per run)."""
    from .camera import Camera
    from .volume import load_volume

    key = (spec.volume, os.path.getmtime(spec.volume), spec.grid, spec.inside, spec.iso, spec.scene,
           spec.settings.shading.color)
    if _WORKER.get("key") != key:
        _WORKER.pop("volume", None)   # one volume at a time: they can be large
        _WORKER["volume"] = spec.build_scene(load_volume(spec.volume, spec.grid, spec.inside))
        _WORKER["key"] = key
        _WORKER["loads"] += 1
    if _WORKER.get("run") != run_id:
        _WORKER["cameras"] = [Camera.from_dict(d) for d in spec.cameras]
        _WORKER["run"] = run_id
    return _WORKER["volume"], _WORKER["cameras"]


def render_chunk(spec: RenderJobSpec, frames: list[int], run_id: str) -> dict:
    """The Dask task: render and write one chunk; returns its frames' timings and who rendered them."""
    from distributed import Event, get_worker

    from .pipeline import SRRenderer

    volume, cameras = _worker_inputs(spec, run_id)
    worker = get_worker()
    stop = Event(f"isosr-cancel-{run_id}")
    renderer = SRRenderer(volume, None, cameras, spec.settings)
    try:
        timings = render_frames(renderer, spec, frames, cancelled=stop.is_set,
                                on_frame=lambda t: worker.log_event(f"isosr-frame-{run_id}", dict(t)))
    finally:
        renderer.close()
    return dict(pid=os.getpid(), volume_loads=_WORKER["loads"], timings=timings)


def _start(cluster: str, settings):
    """(client, local cluster or None, settings with the workers' onnxruntime threads)."""
    distributed = import_distributed()
    kind, arg = parse_cluster(cluster)
    if kind == "tcp":
        try:
            return distributed.Client(arg, timeout="20s"), None, settings
        except (OSError, TimeoutError) as exc:
            raise IsoSRError(f"cannot reach the Dask scheduler at {arg} ({exc}); start one with "
                             f"`dask scheduler` and workers with `dask worker {arg}`") from None
    per = settings.threads or max(1, (os.cpu_count() or 1) // arg)
    # no dashboard; the scheduler's HTTP server (it always has one) on a free port: a cluster already on 8787
    # (another render, a user's own) would make it warn
    local = distributed.LocalCluster(n_workers=arg, threads_per_worker=1, processes=True, dashboard_address=":0",
                                     scheduler_kwargs={"dashboard": False}, memory_limit=0,
                                     silence_logs=logging.ERROR, preload=[__name__],
                                     env={"NUMBA_NUM_THREADS": str(per), "OMP_NUM_THREADS": str(per)})
    client = distributed.Client(local)
    try:
        # every worker registered before the job is scattered to them all: a broadcast reaches only the workers
        # known then, and a worker that dies holding the only copy loses it (and its chunks are cancelled)
        client.wait_for_workers(arg, timeout=120)
    except (TimeoutError, OSError):
        client.close()
        local.close()
        raise IsoSRError(f"the local cluster's {arg} workers did not start within 120 s; try fewer "
                         f"(--cluster local:N)") from None
    return client, local, replace(settings, threads=per)


def chunks_for(frames: list[int], workers: int, warmup: int, restart_every: int, start_frame: int,
               chunk: int | None = None) -> list[list[int]]:
    """The chunks of a run: `chunk` frames each, or batch.default_chunk's length rounded to whole restart
    intervals; cut on the path's grid (from start_frame) so that chunks start on the restarts."""
    if chunk is None:
        chunk = default_chunk(len(frames), workers, warmup)
        if restart_every:
            chunk = max(1, round(chunk / restart_every)) * restart_every
    return plan_chunks(frames, chunk, origin=start_frame)


def run_cluster(spec: RenderJobSpec, frames: list[int], cluster: str, chunk: int | None = None,
                recurrent: bool = True, on_frame=None) -> list[dict]:
    """Render `frames` in chunks (chunks_for) as Dask tasks on `cluster`; recurrent: whether a frame depends on
    the previous one (then a chunk warms up; SRRenderer.recurrent); on_frame(timings) once per frame written, as
    it is written (from a client thread), every frame by the time this returns. Returns one dict per chunk
    (render_chunk's). Ctrl-C stops the chunks between frames and re-raises (on_frame has seen what was written)."""
    distributed = import_distributed()
    client, local, settings = _start(cluster, spec.settings)
    spec = replace(spec, settings=settings)
    workers = max(1, len(client.scheduler_info().get("workers", {})))
    chunks = chunks_for(frames, workers, settings.warmup if recurrent else 0,
                        settings.restart_every if recurrent else 0, spec.start_frame, chunk)
    run_id = uuid.uuid4().hex
    seen, lock = set(), threading.Lock()

    def frame_written(timing):
        with lock:
            if timing["frame"] in seen:   # reported by the worker and again by the chunk's result
                return
            seen.add(timing["frame"])
            if on_frame is not None:
                on_frame(timing)

    idle = False   # no task of this run is writing any more (so a leftover temporary file is a dead writer's)
    try:
        # an event is (time, message); Dask adds the worker's address to a dict message
        client.subscribe_topic(f"isosr-frame-{run_id}",
                               lambda event: frame_written({k: v for k, v in event[1].items() if k != "worker"}))
        stop = distributed.Event(f"isosr-cancel-{run_id}", client=client)
        shared = client.scatter(spec, broadcast=True)   # the camera path travels once per worker, not per chunk
        futures = [client.submit(render_chunk, shared, c, run_id, key=f"isosr-{c[0]:06d}-{run_id}", pure=False)
                   for c in chunks]
        try:
            results = client.gather(futures)
            idle = True
            for t in (t for r in results for t in r["timings"]):   # events still in flight are not waited for
                frame_written(t)
        except KeyboardInterrupt:
            stop.set()   # running chunks end after their current frame; waiting ones start and end at once
            try:
                distributed.wait(futures, timeout=120)
                idle = True
            except Exception:   # noqa: BLE001 - a second Ctrl-C or a lost worker: stop waiting
                pass
            finally:
                client.cancel(futures)
            raise
        except distributed.client.FutureCancelledError as exc:
            raise IsoSRError(f"the cluster cancelled a chunk ({exc})") from None
        except distributed.KilledWorker as exc:
            raise IsoSRError(f"a chunk killed its worker process three times ({exc}); render it alone "
                             f"(without --cluster) to see why") from None
        return results
    finally:
        client.close()
        if local is not None:
            local.close()   # its worker processes are gone
        if local is not None or idle:
            remove_stale_temps(spec.out, [f for c in chunks for f in c])
