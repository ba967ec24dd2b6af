"""The Ray backend on a real Ray instance: the same bytes as the local backend, a worker killed in the
middle of a shard, eval outcomes, and the bad inputs. CI installs the extra (LVS_EXTRAS=ray)."""

import hashlib
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

import lvs.backend  # noqa: F401  (sets RAY_ENABLE_UV_RUN_RUNTIME_ENV before Ray is imported, as the CLI does)
from lvscli import lvs

ray = pytest.importorskip("ray", reason="the Ray extra is not installed (uv sync --extra ray)")

RES = 64
ARGS = ["--split", "train", "--episodes", "6", "--seed", "4", "--resolution", str(RES), "--shard-size", "2"]


def datagen_ds(folder: Path, *extra) -> Path:
    """``--out ds`` run inside ``folder``: the same relative path everywhere, so the dataset cards
    (which record the command) can be compared byte for byte."""
    folder.mkdir(parents=True, exist_ok=True)
    r = lvs("datagen", "--out", "ds", *ARGS, *extra, cwd=folder)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "6/6" in r.stderr  # the progress bar, to the end
    return folder / "ds"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A real Ray head node with 2 CPUs, joined through --ray-address (as a multi-node setup would)."""
    port = _free_port()
    tmp = tmp_path_factory.mktemp("ray")
    # Ray >= 2.5x runs with token authentication: every process of the cluster (the head node, each
    # `lvs --ray-address` driver) reads the same token. A fresh one for this cluster, in the test's folder.
    token = tmp / "auth_token"
    token.write_text(secrets.token_hex(32))
    cli = [sys.executable, "-m", "ray.scripts.scripts"]
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RAY_AUTH_TOKEN_PATH", str(token))
        r = subprocess.run([*cli, "start", "--head", "--num-cpus", "2", "--port", str(port), "--include-dashboard", "false",
                            "--disable-usage-stats"], capture_output=True, text=True, timeout=180, cwd=tmp)
        try:
            assert r.returncode == 0, r.stderr[-2000:]
            yield f"127.0.0.1:{port}"
        finally:
            subprocess.run([*cli, "stop", "--force"], capture_output=True, timeout=120)


@pytest.fixture(scope="module")
def local_ds(tmp_path_factory):
    return datagen_ds(tmp_path_factory.mktemp("local"), "--workers", 1)


def _digest(root: Path) -> dict:
    """Every file's bytes; of meta/lvs.json what defines the data (not the timings)."""
    out = {}
    for f in sorted(root.rglob("*")):
        if f.is_file() and f.name != "lvs.json":
            out[str(f.relative_to(root))] = hashlib.sha1(f.read_bytes()).hexdigest()
    meta = json.loads((root / "meta" / "lvs.json").read_text())
    out["lvs.json"] = {k: v for k, v in meta.items() if k not in ("merge_s", "shard_timings")}
    return out


def test_ray_datagen_writes_the_local_backends_bytes(cluster, local_ds, tmp_path):
    out = datagen_ds(tmp_path, "--workers", 2, "--backend", "ray", "--ray-address", cluster)
    assert _digest(out) == _digest(local_ds)


def _shard_workers() -> list[int]:
    """Ray worker processes running a datagen shard now (Ray names them ray::<task>)."""
    pids = []
    for p in Path("/proc").iterdir():
        try:
            if p.name.isdigit() and (p / "cmdline").read_bytes().startswith(b"ray::_ray_shard_task"):
                pids.append(int(p.name))
        except OSError:
            pass
    return pids


def test_a_worker_killed_mid_shard_is_retried_and_nothing_is_lost(local_ds, tmp_path):
    """No --ray-address: lvs starts its own local instance with --workers CPUs."""
    out = tmp_path / "ds"
    work = tmp_path / ".ds.lvs-work"
    proc = subprocess.Popen([sys.executable, "-m", "lvs.cli.app", "datagen", "--out", "ds", *ARGS, "--workers", "2",
                             "--backend", "ray"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    killed, deadline = None, time.time() + 300
    while killed is None and time.time() < deadline and proc.poll() is None:
        busy = _shard_workers()
        if busy and any(p.name.endswith(".tmp") for p in work.glob("shard-*")):
            killed = busy[0]
            os.kill(killed, signal.SIGKILL)  # in the middle of writing its shard
        time.sleep(0.05)
    _, err = proc.communicate(timeout=600)
    assert killed is not None, "never saw a worker in the middle of a shard"
    assert proc.returncode == 0, err[-3000:]
    meta = json.loads((out / "meta" / "lvs.json").read_text())
    assert [e["episode_index"] for e in meta["episodes"]] == list(range(6))
    assert _digest(out) == _digest(local_ds)  # no episode lost or doubled: the same bytes
    assert not work.exists()


def test_ray_eval_gives_the_local_results(cluster, tmp_path):
    test = tmp_path / "test"
    r = lvs("datagen", "--out", test, "--split", "test", "--episodes", 6, "--seed", 1, "--resolution", RES,
            "--shard-size", 3, "--workers", 2)
    assert r.returncode == 0, r.stderr[-2000:]
    methods = [a for m in ("oracle", "ibvs", "ibvs-gt4-noisydepth", "ibvs-sift-gtdepth") for a in ("--method", m)]
    outs = {}
    for backend in ("local", "ray"):
        extra = ["--backend", "ray", "--ray-address", cluster] if backend == "ray" else []
        r = lvs("eval", "--dataset", test, "--out", tmp_path / backend, *methods, "--video", 1, *extra)
        assert r.returncode == 0, r.stderr[-3000:]
        res = json.loads((tmp_path / backend / "results.json").read_text())
        for m in res["methods"].values():
            m.pop("seconds")
        outs[backend] = json.dumps(res, sort_keys=True)  # as text: NaN equals NaN
        assert (tmp_path / backend / "videos" / "oracle.mp4").stat().st_size > 0
    assert outs["ray"] == outs["local"]
    assert (tmp_path / "ray" / "episodes.csv").read_text() == (tmp_path / "local" / "episodes.csv").read_text()
    assert not list(tmp_path.glob(".lvs-node-check-*"))


def test_ray_eval_workers_reload_a_dataset_rewritten_at_the_same_path(cluster, tmp_path):
    """Workers keep a dataset's env between runs of one Ray session; a dataset regenerated at the
    same path (other episodes) must be read afresh, not scored from the kept one."""
    from eval.runner import EvalConfig, run

    ds = tmp_path / "test"
    ray.init(address=cluster, log_to_driver=False)
    try:
        for seed in (1, 2):
            shutil.rmtree(ds, ignore_errors=True)
            r = lvs("datagen", "--out", ds, "--split", "test", "--episodes", 4, "--seed", seed, "--resolution", RES)
            assert r.returncode == 0, r.stderr[-2000:]
            for backend in ("local", "ray"):
                run(EvalConfig(dataset=ds, out=tmp_path / f"{backend}{seed}", methods=["oracle", "ibvs"], backend=backend,
                               ray_address=cluster, workers=2) if backend == "ray" else
                    EvalConfig(dataset=ds, out=tmp_path / f"{backend}{seed}", methods=["oracle", "ibvs"]))
            rows = {b: (tmp_path / f"{b}{seed}" / "episodes.csv").read_text() for b in ("local", "ray")}
            assert rows["ray"] == rows["local"]
        assert (tmp_path / "local1" / "episodes.csv").read_text() != (tmp_path / "local2" / "episodes.csv").read_text()
    finally:
        ray.shutdown()


def _one_line_exit_2(r) -> str:
    lines = [line for line in r.stderr.strip().splitlines() if line.strip()]
    assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, (r.returncode, r.stderr[-2000:])
    return lines[0]


def test_bad_backend_inputs_one_line_exit_2_nothing_written(tmp_path):
    out = tmp_path / "ds"
    t0 = time.time()
    line = _one_line_exit_2(lvs("datagen", "--out", out, *ARGS, "--backend", "ray", "--ray-address", f"127.0.0.1:{_free_port()}"))
    assert time.time() - t0 < 30 and "cannot reach" in line
    assert "--backend ray" in _one_line_exit_2(lvs("datagen", "--out", out, *ARGS, "--ray-address", "127.0.0.1:6379"))
    assert "--backend" in _one_line_exit_2(lvs("eval", "--dataset", out, "--out", tmp_path / "e", "--backend", "spark"))
    # Ray not installed: a package named ray that cannot be imported shadows the real one
    fake = tmp_path / "noray" / "ray"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("raise ImportError('no ray here')\n")
    env = {**os.environ, "PYTHONPATH": str(fake.parent)}
    assert "uv sync --extra ray" in _one_line_exit_2(lvs("datagen", "--out", out, *ARGS, "--backend", "ray", env=env))
    assert not out.exists() and not (tmp_path / ".ds.lvs-work").exists() and not (tmp_path / "e").exists()


def test_a_task_on_a_node_without_the_folder_is_refused(tmp_path):
    from lvs.backend import FolderNotShared, enter_task, visibility_token

    token = visibility_token(tmp_path)
    enter_task(token)  # this node sees it
    Path(token.split("\n")[1]).unlink()  # as a node with its own, different folder at that path would
    with pytest.raises(FolderNotShared, match="not visible from node"):
        enter_task(token)
