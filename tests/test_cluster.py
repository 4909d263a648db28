"""Chunked renders on Dask (`render --cluster`): equal to a sequential render, resumable, robust to a killed worker
and to Ctrl-C. Dask is in the test requirements: a missing install fails here, it does not skip."""
import glob
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import psutil
import pytest

from isosr_addon import batch, cluster
from isosr_addon.cancel import sigint_deferred
from isosr_addon.cli import main
from isosr_addon.errors import IsoSRError
from isosr_addon.exr import read_exr

from conftest import ROOT

DEMO = os.path.join(ROOT, "demo_data", "vtk_nut.vdb")
ISO = "135.44"


def frames_of(out):
    return sorted(int(os.path.basename(p)[:4]) for p in glob.glob(os.path.join(out, "[0-9]" * 4 + ".exr")))


def largest_difference(a, b, frames):
    """Largest |a - b| over every channel of every frame's EXR (the files must hold the same channels)."""
    worst = 0.0
    for n in frames:
        x, _ = read_exr(os.path.join(a, f"{n:04d}.exr"))
        y, _ = read_exr(os.path.join(b, f"{n:04d}.exr"))
        assert x.keys() == y.keys()
        worst = max(worst, max(float(np.abs(x[k] - y[k]).max()) for k in x))
    return worst


def leftovers(out):
    return [n for n in os.listdir(out) if ".tmp" in n]


@pytest.fixture(scope="module")
def path48(tmp_path_factory):
    """A 48-frame slow orbit (2 degrees a frame) at 64x48, written as a camera file by a still render."""
    out = str(tmp_path_factory.mktemp("path") / "p")
    assert main(["render", DEMO, "--iso", ISO, "--size", "64x48", "--frames", "48", "--azimuth-end", "126",
                 "--upscale", "bilinear", "--end", "1", "--out", out]) == 0
    return os.path.join(out, "camera.json")


def render(out, camera, *extra):
    assert main(["render", DEMO, "--iso", ISO, "--camera", camera, "--out", out, *extra]) == 0
    return out


def test_chunk_plan_is_aligned_and_restarts_at_gaps():
    assert batch.plan_chunks(list(range(1, 11)), 4) == [[1, 2, 3, 4], [5, 6, 7, 8], [9, 10]]
    # frames already done (here 3 and 6) split runs; cuts stay on the path's grid from origin 1
    assert batch.plan_chunks([1, 2, 4, 5, 7, 8, 9, 10], 4, origin=1) == [[1, 2], [4], [5], [7, 8], [9, 10]]
    with pytest.raises(IsoSRError, match="--chunk"):
        batch.plan_chunks([1, 2], 0)
    for frames, workers, warmup in ((48, 2, 4), (1000, 2, 4), (7, 4, 4), (250, 3, 8), (100, 2, 0)):
        k = batch.default_chunk(frames, workers, warmup)
        n = -(-frames // k)
        assert 1 <= k <= frames and (k >= 4 * warmup or k == -(-frames // workers))
        capacity = workers * -(-n // workers) * k   # frames the workers could render in the rounds it takes
        assert 1 - frames / capacity <= 0.15       # e.g. 3 chunks of 16 on 2 workers would idle 25%
    assert cluster.chunks_for(list(range(1, 49)), 2, 4, 12, 1) == [list(range(1, 25)), list(range(25, 49))]


def test_parse_cluster_and_clear_errors(tmp_path, path48, capsys):
    assert cluster.parse_cluster("local:3") == ("local", 3)
    assert cluster.parse_cluster("tcp://10.0.0.2:8786") == ("tcp", "tcp://10.0.0.2:8786")
    for bad in ("local:0", "local:x", "ssh://a", "tcp://nohost"):
        with pytest.raises(IsoSRError, match="--cluster"):
            cluster.parse_cluster(bad)
    base = ["render", DEMO, "--iso", ISO, "--camera", path48, "--upscale", "bilinear"]
    assert main([*base, "--chunk", "4", "--out", str(tmp_path / "a")]) == 2
    assert "--chunk splits a --cluster render" in capsys.readouterr().err
    assert main([*base, "--resume", "--overwrite", "--out", str(tmp_path / "b")]) == 2
    assert "pick one" in capsys.readouterr().err
    assert main([*base, "--cluster", "tcp://127.0.0.1:9", "--end", "2", "--out", str(tmp_path / "c")]) == 2
    assert "cannot reach the Dask scheduler" in capsys.readouterr().err


def test_cluster_render_equals_a_sequential_render_on_every_pass(tmp_path, path48):
    # the fast network with its AO from the LR rays: the accumulated AO's filter (float32 sums, fastmath) can differ
    # by a half-float step between worker processes that compiled its kernels apart (a cold numba cache), so its
    # chunks equal one run within 1e-3 (test_addon's farm chunks, Blender's default); the network's are exact
    cam, fast = path48, ("--model", "fast", "--network-ao", "rays")
    # the fast network, restarting every 12 frames in both renders: chunks of 12 start on restarts -> exact
    seq = render(str(tmp_path / "seq"), cam, *fast, "--restart-every", "12")
    dist = render(str(tmp_path / "dist"), cam, *fast, "--restart-every", "12", "--cluster", "local:2", "--chunk", "12")
    assert frames_of(dist) == list(range(1, 49)) and not leftovers(dist)
    assert largest_difference(seq, dist, range(1, 49)) <= 1e-3
    t = json.load(open(os.path.join(dist, "timings.json")))["frames"]
    assert [f["frame"] for f in t] == list(range(1, 49)) and not any("warmup" in f for f in t)
    # a restart is a real cold start: frames before the first restart equal a render without restarts, later
    # ones differ (the recurrence is not trivially memoryless)
    plain = render(str(tmp_path / "plain"), cam, *fast)
    assert largest_difference(seq, plain, range(1, 13)) == 0.0
    assert largest_difference(seq, plain, [13]) > 1e-3
    # without restarts each chunk warms up 4 frames: the cluster equals the same chunks rendered one by one in
    # this process exactly, and the sequential render as closely as the warm-up allows (scripts/bench_cluster.py)
    warm = render(str(tmp_path / "warm"), cam, *fast, "--cluster", "local:2", "--chunk", "12")
    t = json.load(open(os.path.join(warm, "timings.json")))["frames"]
    assert [f["frame"] for f in t if "warmup" in f] == [13, 25, 37]
    by_chunk = str(tmp_path / "by_chunk")
    for s in (1, 13, 25, 37):
        render(by_chunk, cam, *fast, "--start", str(s), "--end", str(s + 11), "--resume")
    assert largest_difference(warm, by_chunk, range(1, 49)) == 0.0
    assert largest_difference(warm, plain, range(1, 13)) == 0.0
    # frames that do not depend on each other (bilinear) need no restarts to be exact
    a = render(str(tmp_path / "bil_seq"), cam, "--upscale", "bilinear")
    b = render(str(tmp_path / "bil_dist"), cam, "--upscale", "bilinear", "--cluster", "local:2", "--chunk", "12")
    assert largest_difference(a, b, range(1, 49)) == 0.0


def test_a_running_scheduler_renders_the_same_frames(tmp_path, path48):
    """`--cluster tcp://HOST:PORT`: a scheduler started elsewhere (here: in this process, one worker process)."""
    import distributed

    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as lc:
        dist = render(str(tmp_path / "tcp"), path48, "--upscale", "bilinear", "--end", "12",
                      "--cluster", lc.scheduler_address, "--chunk", "5")
        assert len(lc.workers) == 1   # the run used the cluster it was given and left it running
    seq = render(str(tmp_path / "seq"), path48, "--upscale", "bilinear", "--end", "12")
    assert frames_of(dist) == list(range(1, 13)) and largest_difference(seq, dist, range(1, 13)) == 0.0


def test_volume_is_loaded_once_per_worker(tmp_path, path48):
    from isosr_addon.camera import load_camera_path
    from isosr_addon.pipeline import SRSettings

    cams = load_camera_path(path48)
    spec = batch.RenderJobSpec(volume=DEMO, grid=None, inside=None, iso=float(ISO),
                               cameras=tuple(c.to_dict() for c in cams), start_frame=1,
                               settings=SRSettings(upscale="bilinear"), out=str(tmp_path), passes=("Combined",))
    seen = []
    results = cluster.run_cluster(spec, list(range(1, 25)), "local:2", chunk=3, recurrent=False,
                                  on_frame=seen.append)
    assert len(results) == 8 and sorted(t["frame"] for t in seen) == list(range(1, 25))
    loads = {}
    for r in results:
        loads[r["pid"]] = max(loads.get(r["pid"], 0), r["volume_loads"])
    assert set(loads.values()) == {1}
    assert frames_of(str(tmp_path)) == list(range(1, 25))


def _workers_of(proc):
    """The Dask worker processes a CLI run started (multiprocessing children, not its resource tracker)."""
    kids = psutil.Process(proc.pid).children(recursive=True)
    return [k for k in kids if "spawn_main" in " ".join(k.cmdline()) and "resource_tracker" not in
            " ".join(k.cmdline())]


def _start_cli(out, camera, *extra):
    return subprocess.Popen([sys.executable, "-m", "isosr_addon", "render", DEMO, "--iso", ISO, "--camera", camera,
                             "--size", "320x240", "--upscale", "bilinear", "--out", out, *extra],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True,   # its own process group, as a terminal job is, and
                            # Ctrl-C delivered as in a terminal even when pytest itself runs as a background job
                            # (`cmd &` in a script starts it with SIGINT ignored, and children inherit that)
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def _wait_for_frames(proc, out, n, timeout=300):
    """Until n frames are whole (EXR and PNG)."""
    t0 = time.time()
    while sum(batch.is_done(out, f) for f in frames_of(out)) < n:
        assert proc.poll() is None, proc.communicate()
        assert time.time() - t0 < timeout
        time.sleep(0.05)


def test_a_killed_worker_still_yields_every_frame_whole(tmp_path, path48):
    out = str(tmp_path / "kill")
    proc = _start_cli(out, path48, "--cluster", "local:2", "--chunk", "12")
    _wait_for_frames(proc, out, 2)
    victims = _workers_of(proc)
    assert len(victims) == 2
    victims[0].kill()   # SIGKILL: mid-frame, its temporary files stay behind
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    assert frames_of(out) == list(range(1, 49)) and not leftovers(out)
    ref = str(tmp_path / "ref")
    render(ref, path48, "--size", "320x240", "--upscale", "bilinear")
    assert largest_difference(ref, out, range(1, 49)) == 0.0   # every frame whole and right


def test_ctrl_c_keeps_only_whole_frames_and_stops_the_workers(tmp_path, path48):
    out = str(tmp_path / "cancel")
    proc = _start_cli(out, path48, "--cluster", "local:2", "--chunk", "24")
    _wait_for_frames(proc, out, 2)
    workers = _workers_of(proc)
    os.killpg(proc.pid, signal.SIGINT)   # Ctrl-C in a terminal: the whole group, workers included
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130 and "cancelled" in err and "Traceback" not in err, err
    done = frames_of(out)
    assert 2 <= len(done) < 48 and not leftovers(out)
    for n in done:   # each whole: both files, every pass readable
        ch, meta = read_exr(os.path.join(out, f"{n:04d}.exr"))
        assert meta["frame"] == n and "ViewLayer.Combined.A" in ch and os.path.exists(os.path.join(out, f"{n:04d}.png"))
    psutil.wait_procs(workers, timeout=30)
    assert not [w for w in workers if w.is_running() and w.status() != psutil.STATUS_ZOMBIE]
    # the rerun renders only what is missing and ends equal to an uninterrupted render
    before = {n: os.path.getmtime(os.path.join(out, f"{n:04d}.exr")) for n in done}
    r = subprocess.run([sys.executable, "-m", "isosr_addon", "render", DEMO, "--iso", ISO, "--camera", path48,
                        "--size", "320x240", "--upscale", "bilinear", "--out", out, "--resume", "--cluster",
                        "local:2"], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and f"{len(done)} frame(s) already in" in r.stderr, r.stderr
    assert frames_of(out) == list(range(1, 49))
    assert all(os.path.getmtime(os.path.join(out, f"{n:04d}.exr")) == t for n, t in before.items())
    t = json.load(open(os.path.join(out, "timings.json")))["frames"]
    assert [f["frame"] for f in t] == list(range(1, 49))


def test_ctrl_c_of_a_sequential_render_keeps_whole_frames_and_their_timings(tmp_path, path48):
    out = str(tmp_path / "seq_cancel")
    proc = _start_cli(out, path48)
    _wait_for_frames(proc, out, 2)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130 and "cancelled" in err and "Traceback" not in err, err
    done = frames_of(out)
    assert 2 <= len(done) < 48 and not leftovers(out)
    assert all(os.path.exists(os.path.join(out, f"{n:04d}.png")) for n in done)
    t = json.load(open(os.path.join(out, "timings.json")))["frames"]
    assert [f["frame"] for f in t] == done


def test_ctrl_c_of_a_gbuffer_render_keeps_whole_frames(tmp_path, path48):
    """`gbuffer --preview` writes frame N in a thread while N+1 renders: a Ctrl-C after 2 frames stops it after the
    frame in progress, with every frame on disk whole (EXR and PNG) and no temporary file."""
    out = str(tmp_path / "gb_cancel")
    proc = subprocess.Popen([sys.executable, "-m", "isosr_addon", "gbuffer", DEMO, "--iso", ISO, "--camera", path48,
                             "--size", "320x240", "--ao-samples", "4", "--preview", "--out", out],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    _wait_for_frames(proc, out, 2)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130 and "cancelled" in err and "Traceback" not in err, err
    done = frames_of(out)
    assert 2 <= len(done) < 48 and not leftovers(out) and all(batch.is_done(out, n) for n in done)


def _wait_for_numpy(proc, timeout=120):
    """Until the process maps numpy's core extension: it is then past the interpreter's own start-up (a Ctrl-C
    there ends Python itself before any line of ours, "Could not import runpy module", exit 1) and inside the
    CLI's imports. Polled at 2 ms; the start-up takes 25 ms on an idle machine and over 120 ms under CI load."""
    t0 = time.time()
    while time.time() - t0 < timeout and proc.poll() is None:
        try:
            if any("_multiarray_umath" in m.path for m in psutil.Process(proc.pid).memory_maps()):
                return
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            pass
        time.sleep(0.002)
    raise AssertionError("the CLI never loaded numpy")


def test_ctrl_c_while_the_cli_starts_is_a_clean_cancel(tmp_path, path48):
    """Ctrl-C at moments of start-up (libraries loading, arguments, the first frames): every time exit 130 and
    the one-line cancel, never a traceback, an ImportError or a render that goes on (numpy and numba, imported
    under a Ctrl-C, fail as an ImportError or swallow it). Delays count from numpy's load, not from the launch,
    so a loaded machine moves no moment into the interpreter's own start."""
    for i, delay in enumerate((0.0, 0.08, 0.2, 0.35, 0.6)):
        proc = _start_cli(str(tmp_path / f"start{i}"), path48)
        _wait_for_numpy(proc)
        time.sleep(delay)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 130 and "cancelled" in err and "Traceback" not in err, (delay, err)


def test_resume_renders_only_missing_frames_and_refuses_another_path(tmp_path, path48):
    out = render(str(tmp_path / "r"), path48, "--upscale", "bilinear", "--end", "8")
    os.remove(os.path.join(out, "0003.exr"))
    os.remove(os.path.join(out, "0006.png"))   # a frame cut between its EXR and PNG is not whole
    kept = {n: os.path.getmtime(os.path.join(out, f"{n:04d}.exr")) for n in (1, 2, 4, 5, 7, 8)}
    render(out, path48, "--upscale", "bilinear", "--end", "8", "--resume")
    t = json.load(open(os.path.join(out, "timings.json")))["frames"]
    assert [f["frame"] for f in t] == list(range(1, 9))
    assert all(os.path.getmtime(os.path.join(out, f"{n:04d}.exr")) == m for n, m in kept.items())
    assert frames_of(out) == list(range(1, 9))
    # another camera path into the same folder is refused, not mixed in
    assert main(["render", DEMO, "--iso", ISO, "--size", "64x48", "--frames", "8", "--upscale", "bilinear",
                 "--resume", "--out", out]) == 2


def test_missing_dask_is_a_clear_error(monkeypatch):
    import builtins

    real = builtins.__import__

    def no_distributed(name, *a, **kw):
        if name == "distributed" or name.startswith("distributed."):
            raise ImportError(name)
        return real(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_distributed)
    with pytest.raises(IsoSRError, match=r"pip install 'dask\[distributed\]'"):
        cluster.import_distributed()


def test_frames_are_written_while_the_next_one_renders_and_write_errors_surface(tmp_path, monkeypatch):
    """batch.render_frames with a stub renderer: the write of frame n is still running when frame n+1 starts
    rendering (events, not timings), the frames come back in order, and a failed write raises with no half frame."""
    import threading
    from types import SimpleNamespace

    from isosr_addon.pipeline import SRSettings

    started = {n: threading.Event() for n in range(1, 6)}
    overlapped = []

    class Stub:
        def render(self, i, vector=None):
            started[i + 1].set()
            return SimpleNamespace(gbuffer=None, combined=None, cut=False, timings={"total": 0.0})

    def slow_write(g, out, n, **kw):
        nxt = started[n + 1] if n < 3 else None   # the first run renders 1..3
        overlapped.append(nxt.wait(10) if nxt is not None else None)
        for ext in ("exr", "png"):
            if n == 4 and ext == "png":
                raise OSError(28, "No space left on device")
            open(os.path.join(out, f"{n:04d}.{ext}"), "w").close()

    monkeypatch.setattr(batch, "write_frame", slow_write)
    spec = batch.RenderJobSpec(volume="", grid=None, inside=None, iso=0.0, cameras=(), start_frame=1,
                               settings=SRSettings(), out=str(tmp_path))
    seen = []
    assert [t["frame"] for t in batch.render_frames(Stub(), spec, [1, 2, 3], on_frame=seen.append)] == [1, 2, 3]
    assert overlapped == [True, True, None] and [t["frame"] for t in seen] == [1, 2, 3]
    assert all("write_wait" in t for t in seen)
    with pytest.raises(OSError, match="No space"):
        batch.render_frames(Stub(), spec, [4, 5])
    assert not os.path.exists(tmp_path / "0004.exr") and batch.is_done(str(tmp_path), 3)


@pytest.fixture
def python_sigint():
    """Python's own SIGINT handler, as in a terminal, also when pytest runs as a background job (`cmd &` in a
    script starts it with SIGINT ignored)."""
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, before)


def test_a_ctrl_c_while_the_writer_thread_starts_comes_after_it_is_kept(python_sigint):
    """A SIGINT raised inside sigint_deferred() is held: the block runs to its end (the started thread is kept, so
    finish() can join it) and the KeyboardInterrupt comes at its end; the previous handler is back afterwards."""
    before = signal.getsignal(signal.SIGINT)
    reached_end = False
    with pytest.raises(KeyboardInterrupt):
        with sigint_deferred():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)           # the handler runs here, in the main thread, and must not raise
            reached_end = True
    assert reached_end and signal.getsignal(signal.SIGINT) is before
    with sigint_deferred():      # nothing pending: nothing raised
        pass


def test_a_ctrl_c_while_a_frame_is_written_reports_that_frame_before_the_cancel(tmp_path, monkeypatch,
                                                                               python_sigint):
    """Ctrl-C during FrameWriter.finish()'s wait: the frame in flight ends whole on disk and reaches on_written
    (so its timings are kept with it), then the KeyboardInterrupt goes on."""
    import threading
    from types import SimpleNamespace

    def slow_write(g, out, n, **kw):
        time.sleep(0.5)
        for ext in ("exr", "png"):
            open(os.path.join(out, f"{n:04d}.{ext}"), "w").close()

    monkeypatch.setattr(batch, "write_frame", slow_write)
    reported = []
    writer = batch.FrameWriter(lambda n, frame, waited: batch.write_whole_frame(frame, str(tmp_path), n),
                               lambda n, frame: reported.append(n))
    writer.submit(7, SimpleNamespace(gbuffer=None, combined=None, cut=False, timings={"total": 0.0}))
    threading.Timer(0.1, os.kill, (os.getpid(), signal.SIGINT)).start()
    with pytest.raises(KeyboardInterrupt):
        writer.finish()
    assert reported == [7] and batch.is_done(str(tmp_path), 7)


def test_a_first_ctrl_c_asks_to_stop_between_frames_and_a_second_stops_at_once(python_sigint, capsys):
    """GracefulStop: the first SIGINT only sets `requested` (and says so); check() then raises it; a second
    SIGINT raises KeyboardInterrupt where the code is; the handler before it is back afterwards."""
    from isosr_addon.cancel import GracefulStop

    with GracefulStop() as stop:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)
        assert stop.requested and "Ctrl-C again" in capsys.readouterr().err
        with pytest.raises(KeyboardInterrupt):
            stop.check()
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.5)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    with GracefulStop() as stop:   # nothing asked: nothing raised
        stop.check()


def test_a_local_cluster_beside_one_on_the_default_port_starts_without_a_warning(recwarn):
    """Two renders with --cluster at once (or a user's own Dask on 8787): the scheduler's HTTP server takes a free
    port instead of warning that 8787 is in use, and no dashboard is served."""
    import socket

    from isosr_addon.pipeline import SRSettings

    taken = socket.socket()
    try:
        taken.bind(("", 8787))
        taken.listen()
    except OSError:
        pass   # something holds 8787 already: the same condition
    try:
        client, local, _ = cluster._start("local:1", SRSettings())
        try:
            assert local.scheduler.http_server.port != 8787
            assert not [w for w in recwarn if "8787" in str(w.message)]
        finally:
            client.close()
            local.close()
    finally:
        taken.close()
