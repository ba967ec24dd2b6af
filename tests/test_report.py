"""`lvs report page`: real runs and a real evaluation, the page opened in headless Chromium."""

import json
import shutil
from pathlib import Path

import pytest
from lvscli import lvs, one_line_exit2

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]


def browser_check(index: Path, screenshot: Path | None = None) -> dict:
    """Open ``index`` in headless Chromium; return what loaded: tables, images (with their natural
    size), videos (with their duration) and the requests that failed."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        failed = []
        page.on("requestfailed", lambda r: failed.append(r.url))
        page.on("response", lambda r: failed.append(r.url) if r.status >= 400 else None)
        page.goto(index.resolve().as_uri(), wait_until="load")
        page.wait_for_function("""() => [...document.images].every(i => i.complete)
            && [...document.querySelectorAll('video')].every(v => v.readyState >= 1 || v.error)""", timeout=30000)
        got = page.evaluate("""() => ({
            tables: document.querySelectorAll('table').length,
            rows: [...document.querySelectorAll('table')].map(t => t.rows.length),
            images: [...document.images].map(i => [i.getAttribute('src'), i.naturalWidth]),
            videos: [...document.querySelectorAll('video')].map(v => [v.getAttribute('src'), v.duration, v.error && v.error.code]),
        })""")
        if screenshot is not None:
            page.screenshot(path=str(screenshot), full_page=True)
        browser.close()
    got["failed"] = failed
    return got


@pytest.fixture(scope="module")
def report_inputs(tiny_datasets, tmp_path_factory):
    """Two seeds of one pretrain config, one other run, and an evaluation of them with videos."""
    from train.pretrain import PretrainConfig, run

    train, test = tiny_datasets
    root = tmp_path_factory.mktemp("report")
    runs = [run(PretrainConfig(dataset=train, model="lvs", out=root / f"lvs-s{s}", steps=3, batch_size=16, seed=s,
                               checkpoint_every=3)) for s in (0, 1)]
    r = lvs("eval", "--dataset", test, "--out", root / "ev", "--method", "oracle", "--method", runs[0],
            "--method", runs[1], "--method", f"{runs[0]}@smooth5", "--video", 1)
    assert r.returncode == 0, r.stderr[-2000:]
    return root, runs, root / "ev"


@pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="needs Debian's chromium (.ci/run installs it)")
def test_report_page_renders_every_asset(report_inputs, tmp_path):
    root, runs, ev = report_inputs
    r = lvs("report", "page", ev, *runs, "--out", tmp_path / "report")
    assert r.returncode == 0, r.stderr[-2000:]
    md = (tmp_path / "report" / "README.md").read_text()
    # the two seeds are one row with two seeds; each seed's Wilson interval is shown
    row = next(line for line in md.splitlines() if line.startswith("| lvs |"))
    assert "| 2 |" in row and "s0:" in row and "s1:" in row
    assert "| lvs@smooth5 | 1 |" in md and "| oracle | 1 | 100.0 |" in md
    got = browser_check(tmp_path / "report" / "index.html", tmp_path / "shot.png")
    assert got["failed"] == []
    assert got["tables"] == 2 and all(n >= 3 for n in got["rows"])
    assert len(got["images"]) >= 3 and all(w > 0 for _, w in got["images"]), got["images"]
    res = json.loads((ev / "results.json").read_text())
    assert len(got["videos"]) == sum("video" in m for m in res["methods"].values()) == 4
    assert all(d and d > 0 and err is None for _, d, err in got["videos"]), got["videos"]
    assert (tmp_path / "shot.png").stat().st_size > 10_000


def test_report_page_bad_input(report_inputs, tiny_val, tmp_path):
    root, runs, ev = report_inputs
    out = tmp_path / "report"
    r = lvs("report", "page", ev, tmp_path, "--out", out)  # tmp_path is neither a run nor an evaluation
    assert r.returncode == 2 and str(tmp_path) in r.stderr and "neither a run folder" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not out.exists()
    from datagen.generate import DatagenConfig, run

    other_test = run(DatagenConfig(out=tmp_path / "test2", split="test", episodes=2, seed=5, resolution=64, shard_size=2))
    other = tmp_path / "ev-test2"
    assert lvs("eval", "--dataset", other_test, "--out", other, "--method", "oracle").returncode == 0
    r = lvs("report", "page", ev, other, "--out", out)
    one_line_exit2(r, "different test datasets")
    assert not out.exists()
    # a val-split evaluation goes on the page beside the test one, marked as a choice, not a score
    val_ev = tmp_path / "ev-val"
    assert lvs("eval", "--dataset", tiny_val, "--out", val_ev, "--method", "oracle").returncode == 0
    assert lvs("report", "page", ev, val_ev, "--out", out).returncode == 0
    md = (out / "README.md").read_text()
    assert md.index("Choices made on val (not scores)") < md.index("(ev-val) - val split")
    assert md.index("Scored on") < md.index("Choices made on val")
    before = (out / "index.html").read_text()
    r = lvs("report", "page", *runs, "--out", out)
    one_line_exit2(r, "--overwrite")
    assert (out / "index.html").read_text() == before


def test_seeds_group_across_a_field_added_later_with_default_none(tmp_path):
    """A run made before ``model.corr`` existed (no such key) and one made after (``corr: None``)
    differ only in seed: the page groups them into one row."""
    import json

    from eval.seeds import method_key

    model = {"name": "lvs", "resolution": 128, "num_actions": 7}
    for seed, extra in ((0, {}), (1, {"corr": None})):
        d = tmp_path / f"pretrain-lvs-s{seed}"
        d.mkdir()
        ident = {"dataset": "/d/train", "model": {**model, **extra}, "seed": seed, "val": "/d/val"}
        (d / "config.json").write_text(json.dumps({"kind": "lvs-pretrain", "identity": ident}))
    k0, label0, s0 = method_key(str(tmp_path / "pretrain-lvs-s0"))
    k1, label1, s1 = method_key(str(tmp_path / "pretrain-lvs-s1"))
    assert k0 == k1 and label0 == label1 == "pretrain-lvs" and (s0, s1) == (0, 1)
    (tmp_path / "pretrain-lvs-s1" / "config.json").write_text(json.dumps(
        {"kind": "lvs-pretrain", "identity": {"dataset": "/d/other", "model": model, "seed": 1, "val": "/d/val"}}))
    assert method_key(str(tmp_path / "pretrain-lvs-s1"))[0] != k0  # another dataset: another row


def test_seeds_of_pose_runs_started_from_each_seeds_own_regressor_group(tmp_path):
    """``lvs pretrain --model pose --init`` records its init's weights hash, which differs for every
    seed that starts from its own seed's regressor; the page still groups them into one row."""
    import json

    from eval.seeds import method_key

    for seed in (0, 1):
        init, d = tmp_path / f"pose-s{seed}", tmp_path / f"pose-ds-s1{seed}"
        for run, ident in ((init, {"corr": "/c", "seed": seed}),
                           (d, {"corr": "/c", "seed": 10 + seed, "init": str(init), "init_weights": f"{seed:016x}", "servo": "@mirror"})):
            run.mkdir()
            (run / "config.json").write_text(json.dumps({"kind": "lvs-pose", "identity": ident}))
    (k0, label, _), (k1, _, _) = (method_key(str(tmp_path / f"pose-ds-s1{s}") + "@keep0.2") for s in (0, 1))
    assert k0 == k1 and label == "pose-ds@keep0.2"
    ident = json.loads((tmp_path / "pose-ds-s11" / "config.json").read_text())
    ident["identity"]["servo"] = "@keep0.2"
    (tmp_path / "pose-ds-s11" / "config.json").write_text(json.dumps(ident))
    assert method_key(str(tmp_path / "pose-ds-s11") + "@keep0.2")[0] != k0  # another servo in DAgger: another row


def test_seeds_scored_in_different_folders_are_one_row_across_them(report_inputs, tiny_datasets, tmp_path):
    """Each seed evaluated on its own: each folder's table has one seed, and one table above them
    groups the two, with each seed's rate as its own folder scored it."""
    root, runs, _ = report_inputs
    _, test = tiny_datasets
    evs = [tmp_path / f"ev-s{k}" for k in (0, 1)]
    for ev, run in zip(evs, runs):
        assert lvs("eval", "--dataset", test, "--out", ev, "--method", run, "--method", "oracle").returncode == 0
    r = lvs("report", "page", *evs, "--out", tmp_path / "page")
    assert r.returncode == 0, r.stderr[-2000:]
    md = (tmp_path / "page" / "README.md").read_text()
    head, folders = md.split("## Evaluation (ev-s0)")
    assert "seeds grouped across the evaluations" in head
    row = next(line for line in head.splitlines() if line.startswith("| lvs |"))
    rates = [next(m["success_rate"] for m in json.loads((ev / "results.json").read_text())["methods"].values()
                  if m["method"] == str(run)) for ev, run in zip(evs, runs)]
    assert "| 2 |" in row and all(f"s{k}: {100 * v:.1f} [" in row for k, v in enumerate(rates)), row
    assert sum(line.startswith("| oracle |") for line in head.splitlines()) == 1  # one method in both folders: one row
    assert all(line.split("|")[2].strip() == "1" for line in folders.splitlines() if line.startswith("| lvs |"))
    r = lvs("report", "page", evs[0], "--out", tmp_path / "one")  # nothing to group across: no such table
    assert r.returncode == 0 and "grouped across" not in (tmp_path / "one" / "README.md").read_text()
