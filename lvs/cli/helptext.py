"""Long --help texts of the CLI (kept light: no cv2 or torch import)."""

_IBVS_FEATURES = ("gt4", "gtdense", "sift", "orb", "akaze")  # mirrors eval.ibvs (kept light: no cv2 import)
_IBVS_DEPTHS = ("gtdepth", "constdepth", "noisydepth", "nodepth")
METHOD_HELP = (
    "Method, repeatable. oracle; ibvs (= ibvs-gt4-gtdepth); "
    + ", ".join(f"ibvs-{f}-{d}" for f in _IBVS_FEATURES for d in _IBVS_DEPTHS)
    + ", ibvs-corr:CORR_RUN-DEPTH (the learned estimator's features)"
    + ", each optionally followed by IBVS options @continuous (a continuous step instead of the nearest "
    "action), @gainG, @stopPX2 (stop below this mean squared feature error, px^2 at 256x256), @marginPX "
    "(the gt4 grid's margin, px at 256x256), @gridN (an N x N gt4 grid; the authors' is 7), @minvM (stop when the step toward the virtual target is below M m; the authors' 0.02), @turnDEG (the largest turn per step; the authors' 45), @mediandepth / @pointdepth (the features' median depth for every feature - the default with noisydepth - or each feature its own) (e.g. ibvs-gt4-gtdepth@continuous)"
    + "; pbvs (= pbvs-gtdense), pbvs-sift, pbvs-orb, pbvs-akaze, pbvs-corr:CORR_RUN: depth-free PBVS, the goal's bearing and "
    "heading from the planar essential matrix of the matches, steered by the oracle's unicycle law, with options @thrPX "
    "(the RANSAC's Sampson threshold, px at 128x128), @kbetaK, @turnDEG, @strideN (every N-th pixel of a dense map), @itersN (the RANSAC's samples, 256 by default) and, on corr:CORR_RUN, @validP (keep the estimator's "
    "matches with co-visibility above P; 0.5 by default) and @mirror (average its map with that of the pair mirrored), and @odo / @odoSIGMA (steer by all the episode's fits, fused with the "
    "robot's odometry in a robust histogram filter of the goal pose; SIGMA the fit noise in degrees, 6 by default), and @gtdepth (a diagnosis that reads GT depth: a planar PnP "
    "instead of the essential matrix) (e.g. pbvs-corr:models/corr-128@thr2)"
    + "; or an lvs pretrain run directory RUN, optionally followed by correspondence options "
    "@smoothK, @sigmaPX, @coverageP, @dis, @sift, @corr:CORR_RUN (the learned estimator: RGB only), @validP (with @corr: pixels valid above co-visibility probability P, 0.5 by default), @fbPX (with @corr: keep a match only where the goal-to-current estimate returns within PX pixels), @hold (a map with no valid pixel, the target out of view, is replaced by the episode's last map that had one), @track (with the target out of view, turn toward where it was last seen, less the turns taken since), @align (object goals: where the matches show the target at the crop's size but off its place, rotate in place to put it there, a continuous motion as IBVS's), @mirror (test-time mirror augmentation), @unloop (where a view repeats one seen earlier in the episode, the best action not yet taken there) and @epsP (a random action with probability P, seeded by the episode) "
    "(e.g. runs/pretrain-lvs@smooth5@sigma8); or an `lvs pretrain --model pose` run (or its RUN/rounds/rK): the learned pose "
    "regressor on its estimator's map, RGB only, steered by the unicycle law, with @kbetaK, @turnDEG, @odo[SIGMA] (steer by the readings of the episode fused with the odometry), @commitR (below a predicted distance of R m, steer by the odometry toward where the last readings placed the goal) @keepV (the same wherever the map's co-visible share is below V: the goal has left the view; e.g. @keep0.3), @reachR (with @keep / @commit: a placement reached within R m is spent), @searchN (with @reach: first turn for up to N steps looking for the goal), @fuse (with @keep / @commit: always steer to the placements' mean weighted by share / rho^2), @kalphaK (the law's gain on the bearing) and @mirror (each reading averaged with that of the pair flipped left-right) (e.g. runs/pose@kbeta-0.1); pose runs joined with + (RUN+RUN+RUN) are one regressor, their outputs averaged (members on different estimators each read their own estimator's map). Any discrete-action method may add @safe:RUN[@clearD][@widenK][@recallN]: a learned clearance check (an `lvs pretrain --model clearance` run) vetoes an action with less than D m free ahead (0.2 by default) for the nearest heading that has it, with @widenK reading each heading's free distance as the least over it and K headings on each side, and @recallN bounding it also by what the readings of this step and the last N steps mark on a grid carried by the odometry (e.g. models/pose-128@safe:models/clearance-128@clear0.4). Any method may end in @boxS: on object-goal episodes its crop comes "
    "from a noisy detector (the box shifted and rescaled with sigma S of its size; e.g. ibvs@box0.1), and in @partP: "
    "a partial detection, the share P of the crop cut off one side (e.g. RUN@part0.25)."
)

BENCH_HELP = "Print benchmark figures as JSON: bare render fps at 64/128/256, correspondence + overlap ms per frame and its share of a render, env step fps beside bare render fps, datagen frames/s (1 and 2 workers), oracle success rate and bytes per frame, pretrain ms per step of every model at 128/256 and loader samples/s against what training consumes, finetune collector env steps/s beside bare render fps, ms per DQN update at batch 128 per CPU variant and the extrapolated hours of the paper's 50k updates; the correspondence estimator's training ms per step, inference ms per pair (batch 1 and 128), estimator + policy ms per servo step, and the collector's env steps/s with the estimator beside the GT map; the depth-free PBVS's ms per step (its planar-essential fit, on real GT-map matches)."
BACKEND_HELP = ("local (this machine's processes) or ray (each unit a Ray task with one CPU, retried if its worker dies; "
                "needs the extra: uv sync --extra ray). The results are the same either way.")
RAY_ADDRESS_HELP = ("With --backend ray: the cluster's head node HOST:PORT (ray start --head prints it) or auto. "
                    "Default: start a local Ray instance with --workers CPUs. The output folder must be on a "
                    "filesystem every node mounts at the same path.")
