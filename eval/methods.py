"""What ``lvs eval --method`` names: the oracle, an IBVS or PBVS variant with its options, or a policy run
with its correspondence source, each with an optional imperfect detector for object goals."""

from __future__ import annotations

import math
import re
from pathlib import Path

from eval.ibvs import DEPTHS, FEATURES, IBVS
from lvs.controllers import Oracle
from lvs.errors import UserError
from lvs.geometry import NUM_ACTIONS

IBVS_VARIANTS = ["ibvs"] + [f"ibvs-{f}-{d}" for f in FEATURES for d in DEPTHS]


IBVS_OPTIONS = ("@continuous, @gainG, @stopPX2 (mean squared error at 256x256), @marginPX (grid margin at 256x256), "
                "@gridN (N x N grid), @minvM (stop when the step toward the virtual target is below M metres), @turnDEG (largest turn per step), @mediandepth / @pointdepth (the features' median depth for all, the default with noisy depth, or each its own)")


def make_ibvs(method: str, seed: int = 0) -> IBVS:
    """``ibvs[-FEATURES-DEPTH][@option...]``, e.g. ``ibvs-gt4-gtdepth@continuous@gain0.5``, or with
    the learned estimator's features ``ibvs-corr:CORR_RUN-DEPTH``."""
    base, *opts = method.split("@")
    base = "ibvs-gt4-gtdepth" if base == "ibvs" else base
    parts = base.split("-")
    corr_run = None
    if base.startswith("ibvs-corr:") and base.rsplit("-", 1)[-1] in DEPTHS:
        feat, depth = base[5:].rsplit("-", 1)
        corr_run, parts = feat[5:], ["ibvs", "corr", depth]
    elif base not in IBVS_VARIANTS or len(parts) != 3:
        raise UserError(f"unknown method {method!r}; IBVS variants are {', '.join(IBVS_VARIANTS)}, and ibvs-corr:CORR_RUN-DEPTH")
    kw: dict = {}
    for o in opts:
        try:
            if o == "continuous":
                kw["continuous"] = True
            elif o in ("mediandepth", "pointdepth"):
                kw["median_depth"] = o == "mediandepth"
            elif o.startswith("gain"):
                kw["gain"] = float(o[4:])
            elif o.startswith("stop"):
                kw["stop_mse"] = float(o[4:])
            elif o.startswith("margin"):
                kw["margin_px"] = float(o[6:])
            elif o.startswith("grid"):
                kw["grid"] = int(o[4:])
            elif o.startswith("minv"):
                kw["min_v"] = float(o[4:])
            elif o.startswith("turn"):
                kw["max_turn"] = math.radians(float(o[4:]))
            else:
                raise ValueError(o)
        except ValueError:
            raise UserError(f"unknown IBVS option @{o} in {method!r}; use {IBVS_OPTIONS}") from None
    bad = [k for k, ok in (("grid", kw.get("grid", 2) >= 2), ("margin", 0 <= kw.get("margin_px", 0) < 127),
                           ("gain", kw.get("gain", 1) > 0), ("stop", kw.get("stop_mse", 0) >= 0),
                           ("minv", kw.get("min_v", 0) >= 0), ("turn", 0 < kw.get("max_turn", 0.1) <= math.pi / 4)) if not ok]
    if bad:
        raise UserError(f"IBVS option @{bad[0]} out of range in {method!r}: need @grid >= 2, 0 <= @margin < 127, "
                        "@gain > 0, @stop >= 0, @minv >= 0, 0 < @turn <= 45")
    ctrl = IBVS(parts[1], parts[2], seed=seed, corr_run=corr_run, **kw)
    ctrl.name = method
    return ctrl


PBVS_OPTIONS = "@thrPX (Sampson threshold in px at 128x128), @kbetaK (the unicycle law's K_beta), @turnDEG (largest turn per step), @strideN (every N-th pixel of a dense map), @itersN (the RANSAC's 3-point samples, 256 by default), @validP (corr:RUN only: the estimator's co-visibility threshold, 0 < P < 1), @mirror (corr:RUN only: test-time mirror augmentation of the estimate), @odo or @odoSIGMA (fuse the episode's fits with the odometry; SIGMA the fit noise in degrees, 6 by default), @gtdepth (a diagnosis, not depth-free: a planar PnP on the features' GT depth instead of the essential matrix)"


def make_pbvs(method: str, seed: int = 0):
    """``pbvs[-FEATURES][@option...]``: depth-free PBVS (``eval.pbvs``) on ``gtdense`` (the default),
    keypoints, or the learned estimator's map ``corr:CORR_RUN``, e.g. ``pbvs-corr:models/corr-128@thr2``."""
    from eval.goalfilter import SIGMA_DEG
    from eval.pbvs import FEATURES as PBVS_FEATURES, PBVS

    base, *opts = method.split("@")
    feat = "gtdense" if base == "pbvs" else base[5:] if base.startswith("pbvs-") else ""
    corr_run = feat[5:] if feat.startswith("corr:") else None
    if corr_run is None and feat not in PBVS_FEATURES or corr_run == "":
        raise UserError(f"unknown method {method!r}; PBVS variants are pbvs, {', '.join('pbvs-' + f for f in PBVS_FEATURES)} "
                        "and pbvs-corr:CORR_RUN")
    kw: dict = {}
    names = {"thr": ("threshold_px", float), "kbeta": ("k_beta", float), "turn": ("max_turn", lambda x: math.radians(float(x))),
             "stride": ("dense_stride", int), "valid": ("valid", float), "odo": ("odo_sigma", float),
             "iters": ("iterations", int)}
    for o in opts:
        if o == "mirror":
            kw["mirror"] = True
            continue
        if o == "gtdepth":
            kw["pnp_depth"] = "gtdepth"
            continue
        if o == "odo":
            o = f"odo{SIGMA_DEG}"
        m = re.fullmatch(r"(thr|kbeta|turn|stride|valid|odo|iters)(-?\d+\.?\d*|-?\.\d+)", o)
        if m is None:
            raise UserError(f"unknown PBVS option @{o} in {method!r}; use {PBVS_OPTIONS}")
        key, conv = names[m.group(1)]
        kw[key] = conv(m.group(2))
    if not (kw.get("threshold_px", 1) > 0 and 0 < kw.get("max_turn", 0.1) <= math.pi / 4 and kw.get("dense_stride", 1) >= 1
            and 0 < kw.get("valid", 0.5) < 1 and kw.get("odo_sigma", 1) > 0
            and kw.get("iterations", 1) >= 1):
        raise UserError(f"PBVS option out of range in {method!r}: need @thr > 0, 0 < @turn <= 45, @stride >= 1, 0 < @valid < 1, "
                        "@odo > 0, @iters >= 1")
    for opt, what in (("valid", "thresholds the estimator's co-visibility"), ("mirror", "mirrors the estimator's input")):
        if opt in kw and corr_run is None:
            raise UserError(f"@{opt} in {method!r} {what}; it needs pbvs-corr:CORR_RUN")
    ctrl = PBVS("corr" if corr_run else feat, seed=seed, corr_run=corr_run, **kw)
    ctrl.name = method
    return ctrl


POSE_OPTIONS = ("@kalphaK (the unicycle law's K_alpha, 1 by default), @kbetaK (its K_beta, -0.3 by default), @turnDEG (largest turn per step, 45 by default), "
                "@odo or @odoSIGMA (fuse the episode's readings with the odometry, eval.goalfilter; SIGMA in deg, 6 by default), "
                "@commitR (below a predicted distance of R m, steer by the odometry toward where the last readings placed the goal), "
                "@keepV (the same where the map's co-visible share is below V: the goal has left the view), "
                "@reachR (with @commit / @keep: a placement come within R m of is spent, and the reading is followed again), "
                "@searchN (with @reach: first turn at the sharpest for up to N steps to look for the goal; 8 are a full circle), "
                "@fuse (with @commit / @keep: always steer to the weighted mean of the placements, not to the reading), "
                "@mirror (test-time mirror augmentation: each reading averaged with that of the pair flipped left-right), "
                "@corr:CORR_RUN (every regressor reads this estimator's maps instead of the one it was trained on)")


#: the pose servo's numeric options: what a bad value breaks, and an example
_POSE_NUMBER_RULES = {"commit": ("@commit's distance must be positive", "@commit0.5"),
                      "keep": ("@keep's co-visible share must be in (0, 1)", "@keep0.2"),
                      "reach": ("@reach's distance must be positive", "@reach0.2"), "kalpha": ("@kalpha must be positive", "@kalpha1.5"),
                      "search": ("@search's step count must be a positive integer", "@search8")}


def pose_options(method: str) -> dict:
    """Check and read ``make_pose``'s options (everything after the first ``@``) without loading a run,
    so a bad ``--dagger-servo`` stops before any training. Returns the law's keywords (``kw``),
    ``mirror``, ``odo`` (sigma or None), ``memory`` (``GoalMemory``'s keywords for ``@commit`` / ``@keep``
    and their ``@reach``, ``@search``, ``@fuse``, or None), ``corr`` (``@corr:CORR_RUN``'s folder or None),
    ``kalpha`` (or None) and ``name`` (the options as the method's name shows them)."""
    _, *opts = method.split("@")
    kw: dict = {}
    odo = corr = None
    mirror, fuse, num, names = False, False, {}, []  # names: the options as the method's name shows them
    for o in opts:
        if o.startswith("corr:"):
            corr = o[len("corr:"):]
            if not corr or not Path(corr).is_dir():
                raise UserError(f"@corr:{corr} in {method!r} needs an existing estimator run folder "
                                "(`lvs pretrain --model corr --out RUN`), e.g. @corr:models/corr-128-ft5")
            names.append(f"corr:{Path(corr).resolve().name}")
            continue
        names.append(o)
        if o == "mirror":
            mirror = True
            continue
        if o == "fuse":
            fuse = True
            continue
        if (mo := re.fullmatch(r"odo(\d+\.?\d*)?", o)) is not None:
            odo = float(mo.group(1) or 6.0)
            if odo <= 0:
                raise UserError(f"@odo's sigma must be positive in {method!r}")
            continue
        if (mo := re.fullmatch(r"(commit|keep|reach|kalpha|search)(\d+\.?\d*|\.\d+)", o)) is not None:
            name, v = mo.group(1), float(mo.group(2))
            if not (0 < v < 1 if name == "keep" else v >= 1 and v == int(v) if name == "search" else v > 0):
                rule, example = _POSE_NUMBER_RULES[name]
                raise UserError(f"{rule} in {method!r}, e.g. {example}")
            num[name] = v
            continue
        m = re.fullmatch(r"(kbeta|turn)(-?\d+\.?\d*|-?\.\d+)", o)
        if m is None:
            raise UserError(f"unknown pose-regressor option @{o} in {method!r}; use {POSE_OPTIONS}")
        kw["k_beta" if m.group(1) == "kbeta" else "max_turn"] = float(m.group(2)) if m.group(1) == "kbeta" else math.radians(float(m.group(2)))
    if not 0 < kw.get("max_turn", 0.1) <= math.pi / 4:
        raise UserError(f"@turn out of range in {method!r}: need 0 < @turn <= 45")
    commit, keep, reach = num.get("commit"), num.get("keep"), num.get("reach")
    if odo is not None and (commit, keep) != (None, None):
        raise UserError(f"@odo and @commit / @keep in {method!r} are two ways of steering by the odometry; use one")
    if reach is not None and (commit, keep) == (None, None):
        raise UserError(f"@reach in {method!r} spends the odometry memory's placements; add @keepV or @commitR")
    if fuse and (commit, keep) == (None, None):
        raise UserError(f"@fuse in {method!r} steers to the odometry memory's fused placements: it needs @keepV or @commitR "
                        "(not @odo), e.g. @keep0.2@fuse")
    if "search" in num and reach is None:
        raise UserError(f"@search in {method!r} looks around a reached placement before it is spent; add @reachR, e.g. @reach0.2@search8")
    memory = None if (commit, keep) == (None, None) else {  # GoalMemory's arguments
        "commit": commit, "keep": keep, "reach": reach, "search": None if "search" not in num else int(num["search"]), "fuse": fuse}
    return {"kw": kw, "mirror": mirror, "odo": odo, "memory": memory, "corr": corr, "kalpha": num.get("kalpha"),
            "name": "".join(f"@{o}" for o in names)}


def make_pose(method: str, resolution: int):
    """``RUN[@kalphaK][@kbetaK][@turnDEG][@mirror][@corr:CORR_RUN][@odo[SIGMA] | @commitR | @keepV [@reachR [@searchN]] [@fuse]]``: the pose regressor of an ``lvs pretrain --model pose`` run (or of
    its ``rounds/rK``) on its estimator's maps (or ``CORR_RUN``'s), steered by the unicycle law (``train.poseservo``)."""
    from train.poseservo import PoseController

    path = method.split("@")[0]
    po = pose_options(method)
    ctrl = PoseController.from_run([Path(r) for r in path.split("+")], corr=po["corr"], **po["kw"])
    if ctrl.resolution != resolution:
        raise UserError(f"{path} reads {ctrl.resolution}x{ctrl.resolution} images but the test dataset is "
                        f"{resolution}x{resolution}; evaluate on a dataset of its resolution")
    ctrl.name = ctrl.name + po["name"]
    ctrl.mirror = po["mirror"]
    if po["kalpha"] is not None:
        ctrl.k_alpha = po["kalpha"]
    if po["odo"] is not None:
        from eval.goalfilter import GoalFilter

        ctrl.filter = GoalFilter(po["odo"])
    if po["memory"] is not None:
        from eval.goalfilter import GoalMemory

        ctrl.filter = GoalMemory(**po["memory"])
    return ctrl


def check_pose_servo(options: str, resolution: int) -> None:
    """Check a pose servo's options (``--dagger-servo``, e.g. ``@mirror@keep0.2@safe:RUN``) before any
    training: the pose options and, with ``@safe:RUN``, that RUN is a clearance run of this resolution."""
    try:
        base, safe, *_ = safety_of(options)  # a method string with no run: its messages quote the options alone
        if pose_options(base)["corr"] is not None:
            raise UserError("@corr: would drive the rollouts on another estimator's maps than the regressor trains on; "
                            "drop it and give that estimator as --corr")
        if safe is not None:
            load_clearance(safe, resolution, "the pose regressor reads")
    except UserError as e:
        raise UserError(f"--dagger-servo: {e}") from None


def load_clearance(safe: str, resolution: int, what: str = "the test dataset is"):
    """The clearance net of ``@safe:RUN``: RUN must be a clearance run folder trained at ``resolution``
    (``what`` says what has that resolution, for the message)."""
    from train.clearance import load

    if not Path(safe).is_dir():
        raise UserError(f"@safe:{safe} does not exist; give a clearance run folder "
                        "(`lvs pretrain --model clearance --out RUN`), e.g. @safe:models/clearance-128")
    net = load(Path(safe))
    if net.cfg.resolution != resolution:
        raise UserError(f"@safe:{safe} was trained on {net.cfg.resolution}x{net.cfg.resolution} images but {what} "
                        f"{resolution}x{resolution}; train a clearance run at that resolution")
    return net


def make_pose_ensemble(method: str, resolution: int):
    """``RUN+RUN[+RUN…][@opts]``: pose regressors read as one (their outputs averaged,
    ``train.pose.ensemble``). Members that share an estimator read one estimate; members on
    different estimators each read their own (``PoseController.from_run``). The options are
    ``make_pose``'s."""
    from train.pose import is_pose_run

    for r in method.split("@")[0].split("+"):
        if not Path(r).exists():
            raise UserError(f"{r} in {method!r} does not exist; an ensemble joins existing pose run folders with +")
        if not is_pose_run(Path(r)):
            raise UserError(f"{r} in {method!r} is not a pose run (`lvs pretrain --model pose`); only pose regressors join with +")
    return make_pose(method, resolution)


def detector_of(method: str) -> tuple[str, tuple[float, float]]:
    """``METHOD@boxS@partP`` -> (METHOD, (S, P)): on object goals, the crop comes from an imperfect
    detector: shifted and rescaled with sigma S of its size (``lvs.objects.jitter_box``), and with
    the share P of it cut off one side (``lvs.objects.truncate_box``)."""
    keep, det = [], {"box": 0.0, "part": 0.0}
    for i, part in enumerate(method.split("@")):
        m = re.fullmatch(r"(box|part)(\d+\.?\d*|\.\d+)", part) if i else None
        if m:
            det[m.group(1)] = float(m.group(2))
        else:
            keep.append(part)
    if not det["part"] < 1:
        raise UserError(f"{method}: @partP cuts the share P of the crop off one side; use 0 <= P < 1")
    return "@".join(keep), (det["box"], det["part"])


def detector_suffix(det: tuple[float, float]) -> str:
    return (f"@box{det[0]:g}" if det[0] else "") + (f"@part{det[1]:g}" if det[1] else "")


def safety_of(method: str) -> tuple[str, str | None, float, int, int]:
    """``METHOD@safe:RUN[@clearD][@widenK][@recallN]`` -> (METHOD, RUN, D, K, N): the clearance run that
    guards the servo (``train.safe.SafeController``), the free distance it keeps (0.2 m by default),
    how many neighbouring headings on each side an action's free distance is the least over (0) and
    how many earlier steps' readings bound it too (``train.safe.ObstacleMemory``; 0)."""
    keep, run, clear, widen, recall = [], None, None, None, None
    for i, part in enumerate(method.split("@")):
        if i and part.startswith("safe:"):
            run = part[5:]
        elif i and (m := re.fullmatch(r"clear(\d+\.?\d*|\.\d+)", part)):
            clear = float(m.group(1))
        elif i and (m := re.fullmatch(r"widen(\d+)", part)):
            widen = int(m.group(1))
            if not 1 <= widen < NUM_ACTIONS:
                raise UserError(f"@widen in {method!r} counts neighbouring headings; give 1 to {NUM_ACTIONS - 1}, e.g. @widen2")
        elif i and (m := re.fullmatch(r"recall(\d+)", part)):
            recall = int(m.group(1))
            if recall < 1:
                raise UserError(f"@recall in {method!r} counts earlier steps whose readings are remembered; give 1 or more, e.g. @recall10")
        else:
            keep.append(part)
    for opt, val in (("@clear", clear), ("@widen", widen), ("@recall", recall)):
        if val is not None and run is None:
            raise UserError(f"{opt} in {method!r} sets how @safe:RUN checks the actions; add @safe:RUN (an `lvs pretrain --model clearance` run)")
    if run is not None and not run:
        raise UserError(f"@safe: in {method!r} needs a clearance run folder, e.g. @safe:models/clearance-128")
    return "@".join(keep), run, 0.2 if clear is None else clear, widen or 0, recall or 0


def make_controller(method: str, resolution: int, seed: int = 0):
    base, safe, clear, widen, recall = safety_of(method)
    if safe is None:
        return _make_controller(method, resolution, seed)
    from train.safe import SafeController

    net = load_clearance(safe, resolution)
    inner = _make_controller(base, resolution, seed)
    name = (f"{inner.name}@safe:{Path(safe).name}" + (f"@clear{clear:g}" if "@clear" in method else "") + (f"@widen{widen}" if widen else "")
            + (f"@recall{recall}" if recall else ""))
    return SafeController(inner, net, clear, name=name, widen=widen, recall=recall)


def _make_controller(method: str, resolution: int, seed: int = 0):
    if method == "oracle":
        return Oracle()
    if method.startswith("ibvs"):
        return make_ibvs(method, seed)
    if method.startswith("pbvs") and not Path(method.split("@")[0]).exists():
        return make_pbvs(method, seed)
    path, *opts = method.split("@")
    if not Path(path).exists() and "+" not in path:
        raise UserError(f"unknown method {method!r}: not oracle, an IBVS or PBVS variant, or an existing run directory (see lvs eval --help)")
    from train.pose import is_pose_run

    if is_pose_run(Path(path)):
        return make_pose(method, resolution)
    if "+" in path:
        return make_pose_ensemble(method, resolution)
    from lvs.sources import CorrespondenceSource
    from train.policy import PolicyController

    ctrl = PolicyController.from_run(Path(path), CorrespondenceSource.parse(opts) if opts else None, seed=seed)
    if ctrl.resolution != resolution:
        raise UserError(f"{path} was trained at {ctrl.resolution}x{ctrl.resolution} but the test dataset is "
                        f"{resolution}x{resolution}; evaluate on a dataset of the policy's resolution")
    return ctrl
