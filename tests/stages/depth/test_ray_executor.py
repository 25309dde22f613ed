"""Depth on Ray (``depth.executor: ray``) against the local executor, on a Ray cluster the tests start
on this machine (loopback only, two worker processes): bitwise the same maps, a worker killed mid-run,
a killed driver and its rerun, a failing image reported by name, and the error without Ray."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from functools import partial
from pathlib import Path

import pytest
from scenes import render_scene, write_workspace

from mvs_pipeline.config import from_dict
from mvs_pipeline.errors import ConfigError, StageError
from mvs_pipeline.io.depthmap import load_map
from mvs_pipeline.io.views import read_views
from mvs_pipeline.pipeline import run_stage
from mvs_pipeline.stages.depth.config import DepthConfig
from mvs_pipeline.stages.depth.ray import plan_workers

try:
    import ray
except ImportError:
    ray = None
needs_ray = pytest.mark.skipif(ray is None, reason="Ray is not installed (pip install 'mvs_pipeline[ray]')")

REPO = Path(__file__).resolve().parents[3]
run = partial(run_stage, "depth")
# small and fast: 8 images at 192x128, 32 planes, one torch thread (tests/scenes.py sets it for the local run)
DEPTH = {"num_views": 3, "max_image_size": 192, "method": "planesweep", "planes": 32, "device": "cpu"}


@pytest.fixture(scope="module")
def scene():
    return render_scene("table", num_cams=8, width=240, height=180)


@pytest.fixture(scope="module")
def local_maps(scene, tmp_path_factory):
    """{file name: bytes} of every map and preview the local executor writes."""
    ws = write_workspace(scene, tmp_path_factory.mktemp("local") / "ws", with_depth=False)
    summary = run(ws, DepthConfig(**DEPTH))
    assert summary["executor"] == "local" and summary["computed"] == len(scene.names)
    return {p.name: p.read_bytes() for p in sorted(ws.depth_dir.glob("*")) if p.suffix in (".npy", ".png")}


@pytest.fixture(scope="module")
def cluster():
    """A Ray cluster on this machine only: two CPUs (two depth workers), every address 127.0.0.1.

    Ray replaces 127.0.0.1 with the machine's reachable address unless its single-machine mode is on:
    RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 for the processes started from here (Ray reads it when
    imported), and the constant it sets for this process, where Ray is imported already. PYTHONPATH
    makes the worker processes import this checkout's mvs_pipeline. Yields the cluster's address."""
    from ray._private import ray_constants

    saved = {k: os.environ.get(k) for k in ("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "PYTHONPATH")}
    saved_constant = ray_constants.ENABLE_RAY_CLUSTER
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    os.environ["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [saved["PYTHONPATH"]])])
    ray_constants.ENABLE_RAY_CLUSTER = False
    ray.init(address="local", num_cpus=2, include_dashboard=False, _node_ip_address="127.0.0.1",
             logging_level="warning")
    try:
        assert [n["NodeManagerAddress"] for n in ray.nodes()] == ["127.0.0.1"]
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()
        ray_constants.ENABLE_RAY_CLUSTER = saved_constant
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def _children(pid: int) -> set[int]:
    """Every process descended from ``pid`` (from /proc)."""
    parent = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parent[int(stat.parent.name)] = int(fields[1])
    out, frontier = set(), {pid}
    while frontier:
        frontier = {p for p, pp in parent.items() if pp in frontier} - out
        out |= frontier
    return out


def _depth_workers() -> list[int]:
    """Pids of the depth workers (Ray actor processes) of the cluster this test process started."""
    pids = []
    for pid in _children(os.getpid()):
        try:
            if Path(f"/proc/{pid}/cmdline").read_bytes().startswith(b"ray::DepthWorker"):
                pids.append(pid)
        except OSError:
            continue
    return sorted(pids)


def _wait_for(condition, timeout: float, what: str) -> None:
    t0 = time.monotonic()
    while not condition():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.05)


def _maps(ws) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(ws.depth_dir.glob("*")) if p.suffix in (".npy", ".png")}


def test_plan_workers_counts_cpus_gpus_and_memory():
    nodes = [{"CPU": 8, "memory": 12e9}, {"CPU": 2, "memory": 64e9}, {"CPU": 16, "GPU": 2, "memory": 64e9}]
    assert plan_workers(nodes, threads=2, gpus=0, memory=int(4e9)) == 3 + 1 + 8
    assert plan_workers(nodes, threads=1, gpus=0.5, memory=0) == 4  # only the GPU node, two per GPU
    assert plan_workers(nodes, threads=4, gpus=0, memory=int(100e9)) == 0


def test_without_ray_asking_for_it_is_one_clear_error(scene, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    ws = write_workspace(scene, tmp_path / "ws", with_depth=False)
    with pytest.raises(ConfigError, match=r"pip install 'mvs_pipeline\[ray\]'"):
        run(ws, DepthConfig(**DEPTH, executor="ray"))
    # refused before anything is recorded or written: installing Ray and rerunning just works
    assert ws.read_stage_config("depth") is None and not list(ws.depth_dir.glob("*.npy"))
    from mvs_pipeline.cli import main

    assert main(["depth", str(ws.root), "--executor", "ray", "--depth-method", "planesweep"]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert "pip install 'mvs_pipeline[ray]'" in err[-1] and "Traceback" not in "\n".join(err)
    with pytest.raises(ConfigError, match="executor"):
        from_dict(DepthConfig, {"executor": "spark"})
    # the default install has no Ray: the extra is optional
    text = (REPO / "pyproject.toml").read_text()
    deps = text.split("dependencies = [", 1)[1].split("]", 1)[0]
    assert "ray" not in deps and 'ray = ["ray' in text


@needs_ray
def test_ray_maps_are_bitwise_the_local_ones(scene, local_maps, cluster, tmp_path):
    ws = write_workspace(scene, tmp_path / "ws", with_depth=False)
    summary = run(ws, DepthConfig(**DEPTH, executor="ray", ray_threads=1))
    assert summary["executor"] == "ray" and summary["computed"] == summary["num_images"] == len(scene.names)
    assert _maps(ws) == local_maps
    info = summary["ray"]
    assert info["workers_started"] == 2 and info["workers_lost"] == 0 and not info["retried"]
    assert sum(info["workers"].values()) == len(scene.names) and info["devices"] == ["cpu"]
    assert set(summary["images"]) == set(scene.names)
    assert not list(ws.depth_dir.glob(".*.tmp"))
    # resume: a finished stage is skipped; one missing map -> only that one is computed on Ray
    ws.depth_path(scene.names[3]).unlink()
    ws.clear_done("depth")
    again = run(ws, DepthConfig(**DEPTH, executor="ray"))
    assert again["computed"] == 1 and again["resumed"] == len(scene.names) - 1
    assert _maps(ws) == local_maps
    # the executor is volatile: the local executor resumes the Ray run instead of refusing it
    assert run(ws, DepthConfig(**DEPTH))["computed"] == 1


@needs_ray
def test_a_worker_killed_mid_run_still_finishes_every_image(scene, local_maps, cluster, tmp_path):
    ws = write_workspace(scene, tmp_path / "ws", with_depth=False)
    killed: list[int] = []

    def kill_one_worker() -> None:
        # as soon as the first map is written, kill the worker process that is computing an image
        _wait_for(lambda: any(ws.depth_dir.glob("*.depth.npy")), 120, "a first depth map")
        busy = [p for p in _depth_workers()
                if Path(f"/proc/{p}/cmdline").read_bytes().startswith(b"ray::DepthWorker.compute")]
        if busy:
            os.kill(busy[0], signal.SIGKILL)
            killed.append(busy[0])

    killer = threading.Thread(target=kill_one_worker, daemon=True)
    killer.start()
    summary = run(ws, DepthConfig(**DEPTH, executor="ray"))
    killer.join(5)
    assert killed, "no busy worker was found to kill"
    assert summary["computed"] == len(scene.names)
    assert summary["ray"]["workers_lost"] == 1 and summary["ray"]["workers_started"] == 3
    assert len(summary["ray"]["retried"]) == 1 and "worker lost" in next(iter(summary["ray"]["retried"].values()))
    assert _maps(ws) == local_maps  # every image, bit for bit, the retried one included
    assert not list(ws.depth_dir.glob(".*.tmp"))


@needs_ray
def test_rerun_after_a_killed_driver_recomputes_nothing_done(scene, local_maps, cluster, tmp_path):
    ws = write_workspace(scene, tmp_path / "ws", with_depth=False)
    config = tmp_path / "depth.yaml"
    config.write_text("depth:\n" + "".join(f"  {k}: {v}\n" for k, v in DEPTH.items()))
    args = ["depth", str(ws.root), "--config", str(config), "--executor", "ray", "--ray-address", cluster]
    driver = subprocess.Popen([sys.executable, "-m", "mvs_pipeline", *args], cwd=REPO, stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, env={**os.environ, "PYTHONPATH": os.environ["PYTHONPATH"]})
    try:
        _wait_for(lambda: len(list(ws.depth_dir.glob("*.depth.npy"))) >= 2 or driver.poll() is not None, 150,
                  "two depth maps from the driver")
        assert driver.poll() is None, f"the driver ended early: {driver.stderr.read().decode()[-2000:]}"
        driver.send_signal(signal.SIGKILL)
        driver.wait(10)
    finally:
        if driver.poll() is None:
            driver.kill()
        driver.stderr.close()
    # Ray ends the workers of a dead driver; until then one may still finish (and rename) a map
    _wait_for(lambda: not _depth_workers(), 60, "the killed driver's workers to end")
    for path in ws.depth_dir.glob("*.npy"):
        load_map(path)  # whole files only (atomic writes)
    finished = [n for n in scene.names if ws.depth_path(n).is_file() and ws.conf_path(n).is_file()]
    done = {p.name: p.stat().st_mtime_ns for n in finished for p in (ws.depth_path(n), ws.conf_path(n))}
    assert len(finished) >= 2 and ws.read_summary("depth") is None  # killed: the stage is not done
    from mvs_pipeline.cli import main

    assert main(args) == 0  # the same command, resumed (this process is already connected to the cluster)
    summary = ws.read_summary("depth")
    assert summary["computed"] == len(scene.names) - len(finished) and summary["resumed"] == len(finished)
    assert {n: (ws.depth_dir / n).stat().st_mtime_ns for n in done} == done  # untouched
    assert _maps(ws) == local_maps
    assert not list(ws.depth_dir.glob(".*.tmp"))


@needs_ray
def test_a_failing_image_is_retried_then_reported_by_name(scene, cluster, tmp_path):
    ws = write_workspace(scene, tmp_path / "ws", with_depth=False)
    bad = scene.names[0]
    (ws.images_dir / bad).write_bytes(b"not an image")
    views = read_views(ws.pairs_json_path)
    hit = {n for n in scene.names if bad in [n, *views[n].sources[:DEPTH["num_views"] - 1]]}
    with pytest.raises(StageError, match=rf"{len(hit)} image\(s\) failed after 2 tries.*{bad} \(InputError: cannot "
                                         rf"read image") as err:
        run(ws, DepthConfig(**DEPTH, executor="ray", ray_retries=1))
    assert all(n in str(err.value) for n in hit) and "rerun" in str(err.value)
    written = {p.name.split(".")[0] for p in ws.depth_dir.glob("*.depth.npy")}
    assert written == {Path(n).stem for n in scene.names if n not in hit}
    assert ws.read_summary("depth") is None
