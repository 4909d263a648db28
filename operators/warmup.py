"""The ray-caster's kernels compiled in a background thread when the extension is enabled, so that the first F12
after installing does not sit for minutes on numba's compiler. First the default render's kernels ('ready': a
render waits only for these, and says so), then the second compiled version that scenes of several surfaces or
volumes run. The compiled kernels go to numba's on-disk cache, so later Blender sessions load them in seconds
and no warm-up runs."""
from __future__ import annotations

import threading
import time

_STATE = {"state": "idle", "message": "", "thread": None, "seconds": None, "ready": threading.Event()}
COMPILING = "compiling the ray-caster in the background (once after installing, a few minutes)"


def start(settings=None) -> bool:
    """Start the warm-up thread (pipeline.warm_up with `settings`, default: a new scene's Upscaler) unless one runs
    or has finished; returns whether one was started."""
    if _STATE["thread"] is not None:
        return False

    def run():
        t0 = time.perf_counter()
        try:
            from ..isosr_addon.pipeline import SRSettings, warm_up
            from .bridge import DEFAULT_UPSCALER, UPSCALER_MODES

            chosen = settings or SRSettings(**UPSCALER_MODES[DEFAULT_UPSCALER])
            warm_up(chosen)
            _STATE.update(state="ready", seconds=time.perf_counter() - t0)
            ready.set()
            warm_up(chosen, surfaces=2)
        except Exception as exc:   # a render reports the same error with its context; never kill the thread
            if not ready.is_set():
                _STATE.update(state="failed", message=str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
        finally:
            ready.set()

    ready = _STATE["ready"] = threading.Event()
    _STATE.update(state="compiling", message="")
    _STATE["thread"] = threading.Thread(target=run, name="isosr-warm-up", daemon=True)
    _STATE["thread"].start()
    return True


def state() -> str:
    """'idle' (never started), 'compiling', 'ready' or 'failed'."""
    return _STATE["state"]


def running() -> bool:
    """Whether the default render's kernels are still compiling."""
    return _STATE["thread"] is not None and not _STATE["ready"].is_set()


def busy() -> bool:
    """Whether the thread still runs (the second phase included: scenes of several surfaces wait for it)."""
    return _STATE["thread"] is not None and _STATE["thread"].is_alive()


def wait(cancelled=lambda: False, poll: float = 0.2, everything: bool = False) -> bool:
    """Block until the default render's kernels are ready (everything: the whole warm-up has ended), or the
    warm-up failed, or cancelled() is true; returns whether they are."""
    while busy() if everything else running():
        if cancelled():
            return False
        if everything:
            _STATE["thread"].join(poll)
        else:
            _STATE["ready"].wait(poll)
    return True


def status_line() -> str | None:
    """The line a panel or status bar shows, or None when there is nothing to say."""
    if state() == "compiling":
        return COMPILING[0].upper() + COMPILING[1:]
    if state() == "failed":
        return f"Ray-caster warm-up failed: {_STATE['message']} (a render will try again and report it)"
    return None


def _redraw_when_done():
    """bpy.app.timers callback: redraw the Properties editors once the default kernels are ready (the panel's
    line goes)."""
    import bpy

    if running():
        return 1.0
    for win in getattr(bpy.context.window_manager, "windows", []):
        for area in win.screen.areas:
            if area.type == "PROPERTIES":
                area.tag_redraw()
    return None


def register():
    """Start the warm-up when the extension is enabled in the UI and numba's cache lacks the kernels. Background
    runs (`blender -b`) render at once and compile in the render, as the CLI does."""
    import bpy

    from .bridge import kernels_compiled

    if bpy.app.background or kernels_compiled():
        return
    start()
    bpy.app.timers.register(_redraw_when_done, first_interval=1.0)


def unregister():
    import bpy

    if bpy.app.timers.is_registered(_redraw_when_done):
        bpy.app.timers.unregister(_redraw_when_done)
