"""`tagsight batch` / tagsight.batch: Parquet rows against synthetic ground truth, resume after SIGKILL,
broken inputs, the Ray engine (a real local Ray instance), usage errors."""

import json
import os
import pathlib
import random
import shutil
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
import pyarrow.dataset as pads  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

import tagsight  # noqa: E402
from tagsight import batch, synth, video  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
MANIFEST_NAME = batch.MANIFEST


def _cli(*args, **kw):
    env = dict(os.environ, PYTHONPATH=str(ROOT / "python"))
    return subprocess.run([sys.executable, "-m", "tagsight", *map(str, args)], capture_output=True, text=True,
                          env=env, timeout=300, **kw)


def _popen(*args):
    env = dict(os.environ, PYTHONPATH=str(ROOT / "python"))
    return subprocess.Popen([sys.executable, "-m", "tagsight", *map(str, args)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env=env, start_new_session=True)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Four inputs with exact ground truth: two 320x240 hand-held clips with a sidecar camera each (one
    with three blank frames), a 640x360 clip whose camera comes from --camera, and a folder of stills with
    a sidecar camera beside the folder. Returns (folder, camera file for --camera, truth by source)."""
    base = tmp_path_factory.mktemp("batch")
    root = base / "data"
    truth = {}
    (root / "a").mkdir(parents=True)
    synth.write_dataset(root / "a", "handheld", 24, seed=1, video=True, size=(320, 240))
    recs = [json.loads(line) for line in open(root / "a" / "truth.jsonl")]
    (root / "a" / "video.camera.json").write_text(json.dumps({"K": recs[0]["K"]}))
    truth[str(root / "a" / "video.mp4")] = recs
    (root / "b").mkdir()
    recs = []
    with video.open_sink(root / "b" / "clip.mp4", fps=25, crf=16) as sink:
        for i, (img, t) in enumerate(synth.handheld_sequence(24, 320, 240, seed=2, fps=25)):
            if 8 <= i < 11:  # frames without a tag
                img, t = np.full_like(img, 120), dict(t, tags=[])
            sink.write(img)
            recs.append(synth.truth_to_json(t))
    (root / "b" / "clip.camera.json").write_text(json.dumps({"K": recs[0]["K"]}))
    truth[str(root / "b" / "clip.mp4")] = recs
    (root / "c").mkdir()
    synth.write_dataset(root / "c", "handheld", 20, seed=3, video=True, size=(640, 360))
    recs = [json.loads(line) for line in open(root / "c" / "truth.jsonl")]
    cam_c = base / "cam_c.json"
    cam_c.write_text(json.dumps({"K": recs[0]["K"]}))
    truth[str(root / "c" / "video.mp4")] = recs
    synth.write_dataset(root / "stills", "standard", 4, seed=4, size=(320, 240))
    tj = json.load(open(root / "stills" / "truth.json"))
    (root / "stills.camera.json").write_text(json.dumps({"K": tj["K"]}))
    for fr in tj["frames"]:
        truth[str(root / "stills" / fr["file"])] = [fr]
    return root, cam_c, truth


@pytest.fixture(scope="module")
def reference(data, tmp_path_factory):
    """An uninterrupted local run over `data` (2 workers): (output folder, manifest, table)."""
    root, cam_c, _ = data
    out = tmp_path_factory.mktemp("ref") / "results"
    m = batch.run([root], out, workers=2, camera=str(cam_c), progress=False)
    return out, m, batch.load(out)


def _rows_by_frame(table):
    d = {}
    for r in table.to_pylist():
        d.setdefault((r["source"], r["frame"]), []).append(r)
    return d


def _angle_deg(R1, R2):
    return np.degrees(np.arccos(np.clip((np.trace(R1.T @ R2) - 1) / 2, -1, 1)))


def test_rows_match_the_ground_truth(data, reference):
    root, cam_c, truth = data
    out, m, table = reference
    assert m["summary"] == {"inputs": 4, "done": 4, "partial": 0, "failed": 0, "frames": 72, "detections": 69}
    assert table.schema.names == [c[0] for c in batch.COLUMNS]
    rows = _rows_by_frame(table)
    # Every frame of every input has rows, and nothing else has: no frame missing, none twice.
    expected = set()
    for src, recs in truth.items():
        frames = range(len(recs)) if src.endswith(".mp4") else [0]
        expected |= {(src, i) for i in frames}
    assert set(rows) == expected
    n_none = 0
    for (src, i), rs in rows.items():
        t = truth[src][i if src.endswith(".mp4") else 0]
        if not t["tags"]:
            assert len(rs) == 1 and rs[0]["state"] == "none" and rs[0]["id"] is None and rs[0]["x0"] is None
            n_none += 1
            continue
        assert sorted(r["id"] for r in rs) == sorted(tag["id"] for tag in t["tags"]), (src, i)
        for tag in t["tags"]:
            r = min((r for r in rs if r["id"] == tag["id"]),
                    key=lambda r: abs(r["x0"] - tag["corners"][0][0]) + abs(r["y0"] - tag["corners"][0][1]))
            got = np.array([[r[f"x{k}"], r[f"y{k}"]] for k in range(4)])
            assert np.abs(got - np.array(tag["corners"])).max() < 0.5, (src, i)
            assert r["state"] in ("detected", "from_track") and r["id_certain"] is True and r["family"] == "course"
            # The pose used the right camera (the sidecar's, else --camera): t and R as rendered.
            tt, R = np.array(tag["t"]), np.array(tag["R"])
            t_got = np.array([r["t_x"], r["t_y"], r["t_z"]])
            assert np.linalg.norm(t_got - tt) < 0.03 * np.linalg.norm(tt), (src, i)
            assert _angle_deg(tagsight.rodrigues([r["rvec_x"], r["rvec_y"], r["rvec_z"]]), R) < 3.0
            assert 0 <= r["reprojection_error"] < 1.0
        if src.endswith(".mp4"):
            assert rs[0]["time"] == pytest.approx(t["time"], abs=1e-3)
        else:
            assert rs[0]["time"] is None
    assert n_none == 3
    # Camera, tag size, version and detector parameters in each file's footer.
    e = {x["input"]: x for x in m["inputs"]}
    info = batch.file_metadata(out / e[str(root / "a" / "video.mp4")]["output"])
    assert info["parameters"]["camera"]["source"] == str(root / "a" / "video.camera.json")
    assert info["parameters"]["tag_size"] == 1.0 and info["tagsight_version"] == tagsight.__version__
    assert info["parameters"]["detector"]["decimate"] == 2
    assert info["result"]["status"] == "done" and info["result"]["frames"] == 24
    assert e[str(root / "c" / "video.mp4")]["camera"] == "--camera"
    assert e[str(root / "stills")]["camera"] == str(root / "stills.camera.json")
    assert e[str(root / "stills")]["kind"] == "images" and e[str(root / "stills")]["frames"] == 4


def test_pyarrow_dataset_reads_the_folder_as_it_is(reference):
    out, m, table = reference
    (out / ".stray.parquet.tmp").write_bytes(b"half a file")  # as a killed run leaves it
    try:
        t = pads.dataset(str(out), format="parquet").to_table()
    finally:
        (out / ".stray.parquet.tmp").unlink()
    assert t.num_rows == table.num_rows == 72 - 3 + 3
    assert batch.load(out, columns=["source", "frame", "id"]).schema.names == ["source", "frame", "id"]
    with pytest.raises(ValueError, match="unknown column"):
        batch.load(out, columns=["nope"])
    with pytest.raises(ValueError, match="not a tagsight batch output"):
        batch.load(out.parent)


def test_rows_are_written_in_bounded_row_groups(data, tmp_path):
    """Rows leave the worker's memory every row_group_rows rows (a long video does not accumulate)."""
    root, cam_c, _ = data
    m = batch.run(root / "a" / "video.mp4", tmp_path / "o", workers=1, row_group_rows=5, progress=False)
    f = pq.ParquetFile(tmp_path / "o" / m["inputs"][0]["output"])
    assert f.metadata.num_rows == 24
    assert f.metadata.num_row_groups == 5
    assert max(f.metadata.row_group(i).num_rows for i in range(5)) == 5


def test_rerun_skips_what_is_done_and_redoes_what_changed(data, reference, tmp_path):
    import shutil

    root, cam_c, _ = data
    out = tmp_path / "results"
    shutil.copytree(reference[0], out)
    m = batch.run([root], out, workers=2, camera=str(cam_c), progress=False)
    assert m["last_run"]["skipped"] == 4 and m["last_run"]["to_process"] == 0
    assert batch.load(out).equals(reference[2])
    # A changed input is redone, only it.
    src = root / "b" / "clip.mp4"
    st = src.stat()
    try:
        os.utime(src, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
        m = batch.run([root], out, workers=2, camera=str(cam_c), progress=False)
    finally:
        os.utime(src, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert m["last_run"]["skipped"] == 3 and m["last_run"]["to_process"] == 1
    assert batch.load(out).equals(reference[2])
    # Other parameters: everything is redone, with them (t in units of the new tag size).
    m = batch.run([root], out, workers=2, camera=str(cam_c), tag_size=2.0, progress=False)
    assert m["last_run"]["to_process"] == 4 and m["summary"]["done"] == 4
    t2, t1 = batch.load(out, columns=["t_z"]).column(0), reference[2].column("t_z")
    assert np.allclose(np.array(t2.to_pylist(), dtype=float), 2 * np.array(t1.to_pylist(), dtype=float),
                       equal_nan=True)


def _children(pid):
    out = []
    for task in pathlib.Path(f"/proc/{pid}/task").iterdir():
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def _live_in_group(pgid):
    """The processes of process group `pgid` that are neither gone nor zombies."""
    live = []
    for d in pathlib.Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()  # state, ppid, pgrp, ...
        if int(fields[2]) == pgid and fields[0] != "Z":
            live.append(int(d.name))
    return live


def _cmdline(pid):
    try:
        return pathlib.Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="kills and /proc: Linux")
def test_sigkill_at_random_points_then_resume_gives_the_same_rows(data, reference, tmp_path):
    root, cam_c, _ = data
    out = tmp_path / "results"
    args = ["batch", root, "-o", out, "--camera", cam_c, "--workers", "2"]
    ref_files = {e["input"]: pq.read_table(reference[0] / e["output"]).replace_schema_metadata(None)
                 for e in reference[1]["inputs"]}
    # How long an uninterrupted run takes here (into a scratch folder), to kill within it.
    t0 = time.perf_counter()
    r = _cli(*args[:3], tmp_path / "scratch", *args[4:])
    full = time.perf_counter() - t0
    assert r.returncode == 0, r.stderr
    assert batch.load(tmp_path / "scratch").equals(reference[2])  # the CLI and the API agree
    rng = random.Random(1234)
    interrupted = 0
    # Kill at random points of the run; the machine's load moves how long a run takes, so the kills go
    # on (at most 12) until at least 3 of them interrupted a run in progress (and at least 5 were made).
    for k in range(12):
        if k >= 5 and interrupted >= 3:
            break
        p = _popen(*args)
        time.sleep(rng.uniform(0.05, 0.6) * full)
        finished = p.poll() is not None  # (poll reaps a finished run: then there is nothing to kill)
        if not finished:
            p.send_signal(signal.SIGKILL)
        p.wait()
        # No worker outlives the killed run.
        deadline = time.time() + 5
        while time.time() < deadline:
            try:
                os.killpg(p.pid, 0)
            except ProcessLookupError:
                break
            time.sleep(0.05)
        else:
            os.killpg(p.pid, signal.SIGKILL)
            pytest.fail("a worker outlived the killed run")
        # Whatever is there under a final name is complete and holds exactly the right rows.
        done = 0
        for f in out.glob("*.parquet"):
            info = batch.file_metadata(f)
            assert info["result"]["status"] == "done"
            assert pq.read_table(f).replace_schema_metadata(None).equals(ref_files[info["input"]])
            done += 1
        interrupted += (done < 4 and not finished)
        if done == 4 and k < 11:
            # Everything was done before the kill: start over, so the next kills have a run to interrupt.
            shutil.rmtree(out)
    assert interrupted >= 3, "the kills all came too late to interrupt anything"
    r = _cli(*args)
    assert r.returncode == 0, r.stderr
    assert batch.load(out).equals(reference[2])
    m = batch.read_manifest(out)
    assert m["summary"]["done"] == 4 and m["summary"]["frames"] == 72
    assert not list(out.glob(".*.parquet.tmp"))


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="kills: Linux")
def test_workers_die_with_a_killed_run(data, tmp_path):
    """A worker must not finish its input after its run was killed (it would race the rerun)."""
    root, _, _ = data
    frame = next(synth.handheld_sequence(1, 320, 240, seed=5))[0]
    long_clip = tmp_path / "long.mp4"
    rng = np.random.default_rng(0)
    with video.open_sink(long_clip, fps=30) as sink:
        for _ in range(900):
            sink.write(np.clip(frame.astype(np.int16) + rng.integers(-3, 4, frame.shape), 0, 255).astype(np.uint8))
    out = tmp_path / "o"
    p = _popen("batch", long_clip, "-o", out, "--workers", "1")
    try:
        deadline = time.time() + 60
        while not list(out.glob(".*.parquet.tmp")) and time.time() < deadline and p.poll() is None:
            time.sleep(0.01)
        assert list(out.glob(".*.parquet.tmp")), "the worker never started writing"
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        # A killed worker stays a zombie until its new parent reaps it, and a container's init may never
        # do so: a process counts as alive here unless it is gone or a zombie.
        deadline = time.time() + 10
        while _live_in_group(p.pid) and time.time() < deadline:
            time.sleep(0.05)
        assert not _live_in_group(p.pid), [_cmdline(q) for q in _live_in_group(p.pid)]
        time.sleep(0.5)
        assert not list(out.glob("*.parquet"))
    finally:
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc: Linux")
def test_a_dead_worker_fails_its_input_and_the_rest_goes_on(data, tmp_path):
    root, cam_c, _ = data
    inputs = [root / "a" / "video.mp4", root / "b" / "clip.mp4", root / "c" / "video.mp4"]
    killed = []

    def killer():
        deadline = time.time() + 60
        while time.time() < deadline and not killed:
            # Kill the worker once it is writing its first input (not while it starts up or waits idle:
            # an idle worker's death costs no input, it is replaced).
            if not list((tmp_path / "o").glob(".*.tmp")):
                time.sleep(0.002)
                continue
            for c in _children(os.getpid()):
                if "spawn_main" in _cmdline(c):
                    os.kill(c, signal.SIGKILL)
                    killed.append(c)
                    return
            time.sleep(0.005)

    th = threading.Thread(target=killer)
    th.start()
    m = batch.run(inputs, tmp_path / "o", workers=1, progress=False)
    th.join()
    assert killed
    st = {e["input"]: e for e in m["inputs"]}
    failed = [e for e in st.values() if e["status"] == "failed"]
    assert len(failed) == 1 and "worker process died (killed by signal 9" in failed[0]["error"]
    assert failed[0]["input"] == str(inputs[0])
    assert sum(e["status"] == "done" for e in st.values()) == 2
    m = batch.run(inputs, tmp_path / "o", workers=1, progress=False)  # the rerun redoes the failed one only
    assert m["last_run"]["to_process"] == 1 and m["summary"]["done"] == 3


def test_broken_folder(data, tmp_path):
    root, _, _ = data
    d = tmp_path / "season"
    d.mkdir()
    good = d / "good.mp4"
    good.write_bytes((root / "a" / "video.mp4").read_bytes())
    (d / "good.camera.json").write_text((root / "a" / "video.camera.json").read_text())
    full = (root / "b" / "clip.mp4").read_bytes()  # fragmented: the first half still decodes
    (d / "cut_fragmented.mp4").write_bytes(full[: len(full) // 2])
    whole = good.read_bytes()  # the index at the end: nothing decodes without it
    (d / "cut.mp4").write_bytes(whole[: len(whole) // 2])
    (d / "empty.mp4").write_bytes(b"")
    (d / "text.mp4").write_text("this is not a video\n")
    out = tmp_path / "results"
    r = _cli("batch", d, "-o", out)
    assert r.returncode == 1, r.stderr
    assert "Traceback" not in r.stderr
    errs = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(errs) == 4 and all(line.startswith("tagsight: error: ") for line in errs)
    assert r.stdout.count("\n") == 1 and "5 inputs: 1 done, 1 partial, 3 failed" in r.stdout
    m = batch.read_manifest(out)
    st = {pathlib.Path(e["input"]).name: e for e in m["inputs"]}
    assert st["good.mp4"]["status"] == "done" and st["good.mp4"]["frames"] == 24
    assert st["good.mp4"]["detections"] == 24 and st["good.mp4"]["camera"].endswith("good.camera.json")
    assert st["cut_fragmented.mp4"]["status"] == "partial" and "truncated" in st["cut_fragmented.mp4"]["error"]
    assert 0 < st["cut_fragmented.mp4"]["frames"] < 24
    assert st["empty.mp4"]["status"] == "failed" and "empty file" in st["empty.mp4"]["error"]
    for name in ("cut.mp4", "text.mp4"):
        assert st[name]["status"] == "failed" and "cannot read video" in st[name]["error"]
        assert st[name]["output"] is None
    t = batch.load(out)
    assert t.num_rows == 24 + st["cut_fragmented.mp4"]["frames"]
    assert batch.load(out, include_partial=False).num_rows == 24
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == sorted(
        [MANIFEST_NAME, st["good.mp4"]["output"], st["cut_fragmented.mp4"]["output"]])


def test_an_unreadable_image_makes_its_folder_partial(data, tmp_path):
    root, _, truth = data
    d = tmp_path / "shoot"
    d.mkdir()
    for name in ("000000.png", "000001.png"):
        (d / name).write_bytes((root / "stills" / name).read_bytes())
    (d / "000002.png").write_bytes(b"\x89PNG\r\n\x1a\n not really")
    single = root / "stills" / "000003.png"  # an image named on its own is an input by itself
    m = batch.run([d, single], tmp_path / "o", progress=False)
    st = {pathlib.Path(e["input"]).name: e for e in m["inputs"]}
    assert st["shoot"]["status"] == "partial" and st["shoot"]["frames"] == 2
    assert "000002.png" in st["shoot"]["error"] and "cannot read image" in st["shoot"]["error"]
    assert st["000003.png"]["status"] == "done" and st["000003.png"]["kind"] == "images"
    t = batch.load(tmp_path / "o")
    got = {pathlib.Path(r["source"]).name: r["id"] for r in t.select(["source", "id"]).to_pylist()}
    assert t.num_rows == 3 and got == {n: truth[str(root / "stills" / n)][0]["tags"][0]["id"]
                                       for n in ("000000.png", "000001.png", "000003.png")}


def test_a_bad_sidecar_fails_that_input_only(data, tmp_path):
    root, _, _ = data
    d = tmp_path / "in"
    d.mkdir()
    for name in ("x.mp4", "y.mp4"):
        (d / name).write_bytes((root / "a" / "video.mp4").read_bytes())
    (d / "x.camera.json").write_text('{"K": [[1, 0], [0, 1]]}')
    m = batch.run(d, tmp_path / "o", progress=False)
    st = {pathlib.Path(e["input"]).name: e for e in m["inputs"]}
    assert st["x.mp4"]["status"] == "failed" and "sidecar camera" in st["x.mp4"]["error"]
    assert st["y.mp4"]["status"] == "done" and st["y.mp4"]["camera"] is None
    assert batch.load(tmp_path / "o").column("t_z").null_count == 24  # no camera: no poses


def test_usage_errors_are_one_line_and_exit_2(data, tmp_path):
    root, cam_c, _ = data
    cases = [
        (["batch", root, "-o", root / "a" / "results"], "inside the input folder"),
        (["batch", tmp_path / "missing.mp4", "-o", tmp_path / "o"], "no such file or folder"),
        (["batch", str(tmp_path / "*.mkv"), "-o", tmp_path / "o"], "no file matches"),
        (["batch", root, "-o", tmp_path / "o", "--camera", "1,2,3"], "camera"),
        (["batch", root, "-o", tmp_path / "o", "--workers", "0"], "workers must be a positive integer"),
        (["batch", root, "-o", tmp_path / "o", "--address", "127.0.0.1:6379"], "--address needs --engine ray"),
        (["batch", root, "-o", cam_c], "is not a folder"),
    ]
    for args, msg in cases:
        r = _cli(*args)
        assert r.returncode == 2, (args, r.stderr)
        assert r.stderr.startswith("tagsight: error: ") and r.stderr.count("\n") == 1, r.stderr
        assert msg in r.stderr, (msg, r.stderr)
    assert not (tmp_path / "o").exists()  # nothing was started


def test_one_run_per_output_folder(data, tmp_path):
    root, _, _ = data
    out = tmp_path / "o"
    with _held_lock(out):
        with pytest.raises(batch.BatchUsageError, match="another tagsight batch run"):
            batch.run(root / "a" / "video.mp4", out, progress=False)


class _held_lock:
    def __init__(self, out):
        out.mkdir(parents=True, exist_ok=True)
        self.lock = batch._Lock(str(out))

    def __enter__(self):
        return self.lock.__enter__()

    def __exit__(self, *exc):
        self.lock.__exit__(*exc)


def test_progress_bar_over_inputs_and_frames(data, tmp_path, capsys):
    root, _, _ = data
    batch.run([root / "a" / "video.mp4", root / "stills"], tmp_path / "o", workers=1, progress=True)
    err = capsys.readouterr().err
    last = err.rstrip("\n").split("\r")[-1]
    assert "2/2 inputs" in last and "28/28 frames" in last


def test_rows_for_frame_adapter():
    """The one mapping of a Detection to columns: states, and defaults for fields Detection lacks."""
    c = np.array([[10.0, 10], [20, 10], [20, 20], [10, 20]])
    H = np.eye(3)
    d1 = tagsight.Detection(3, c, H, 0.8)
    d2 = tagsight.Detection(5, c + 30, H, 0.4, id_from_track=True)
    d3 = tagsight.Detection(5, c + 60, H, 0.0, bridged=True)
    rows = batch._rows_for_frame("v.mp4", 7, 0.25, [d1, d2, d3])
    assert [r["state"] for r in rows] == ["detected", "from_track", "bridged"]
    assert all(r["id_certain"] is True and r["family"] == "course" and r["frame"] == 7 for r in rows)
    assert rows[1]["x2"] == 50.0 and rows[1]["y3"] == 50.0 and "t_x" not in rows[0]
    (none,) = batch._rows_for_frame("v.mp4", 8, 0.3, [])
    assert none["state"] == "none" and "id" not in none
    names = {c[0] for c in batch.COLUMNS}
    assert all(set(r) <= names for r in rows)


# ------------------------------------------------------------------------------------------- Ray


@pytest.fixture(scope="module")
def ray_session():
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield ray
    ray.shutdown()


def test_ray_engine_writes_the_same_files(data, reference, ray_session, tmp_path):
    root, cam_c, _ = data
    out = tmp_path / "results"
    m = batch.run([root], out, engine="ray", camera=str(cam_c), progress=False)
    assert ray_session.is_initialized()  # the run used the session it found, and left it running
    assert m["summary"] == reference[1]["summary"] and m["last_run"]["engine"] == "ray"
    assert batch.load(out).equals(reference[2])
    ref = {e["input"]: e for e in reference[1]["inputs"]}
    for e in m["inputs"]:
        assert e["output"] == ref[e["input"]]["output"] and e["parameters"] == ref[e["input"]]["parameters"]
        assert (pq.read_table(out / e["output"]).replace_schema_metadata(None)
                .equals(pq.read_table(reference[0] / e["output"]).replace_schema_metadata(None)))
    # A rerun with the other engine skips it all: the files do not depend on the engine.
    m = batch.run([root], out, engine="local", camera=str(cam_c), progress=False)
    assert m["last_run"]["skipped"] == 4


def test_ray_engine_records_broken_inputs(data, ray_session, tmp_path):
    root, _, _ = data
    d = tmp_path / "in"
    d.mkdir()
    (d / "good.mp4").write_bytes((root / "a" / "video.mp4").read_bytes())
    (d / "text.mp4").write_text("not a video")
    m = batch.run(d, tmp_path / "o", engine="ray", progress=False)
    st = {pathlib.Path(e["input"]).name: e for e in m["inputs"]}
    assert st["good.mp4"]["status"] == "done" and st["good.mp4"]["frames"] == 24
    assert st["text.mp4"]["status"] == "failed" and "cannot read video" in st["text.mp4"]["error"]
