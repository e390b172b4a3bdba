#!/usr/bin/env python3
r"""How close can a causal estimator get to the batch? The causal bound of a drive.

    python tools/causal_bound.py --sim hk_drive_dynamic --method fgo-ne \
        --set graph.lidar_odometry=true
    python tools/causal_bound.py --obs OBS --nav NAV [--nav NAV] --truth CSV \
        --set gnss.systems=[G,C] --set graph.tdcp=true --every 15
    python tools/causal_bound.py --dir SIMULATED_FOLDER --method fgo-ne      # fgnss simulate's
    python tools/causal_bound.py --obs OBS --nav NAV --truth CSV --bag BAG --method fgo-ne

For every `--every`-th epoch with truth, the batch graph of `--method` (fgo or fgo-ne) is
solved over the epochs up to it and only that epoch's fix is kept: each fix uses the past
alone, converged as the batch converges (the inputs prepared as the online modes prepare
them: a stop from the epoch the detector declares it, not backfilled). Prints the
3D MAE at those epochs of the batch, of that causal bound, and of the online modes (isam2,
fixed-lag; -ne with fgo-ne), with their ratios to the batch: an online mode at the bound has
nothing left to gain from its solver, only from the model.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--sim", help="an embedded simulated drive (fgnss.datasets)")
    ap.add_argument("--dir", help="a folder written by fgnss simulate")
    ap.add_argument("--bag", help="the drive's ROS bag (LiDAR, IMU) with --obs")
    ap.add_argument("--obs")
    ap.add_argument("--nav", action="append", default=[])
    ap.add_argument("--truth")
    ap.add_argument("--method", default="fgo", choices=["fgo", "fgo-ne"])
    ap.add_argument("--every", type=int, default=1, help="every N-th epoch with truth")
    ap.add_argument("--set", dest="sets", action="append", default=[])
    args = ap.parse_args()

    from fgnss.sources.drive import Drive

    drive: Drive
    if args.sim:
        from fgnss.datasets import ensure_dataset
        from fgnss.sources.drive import simulated

        drive = simulated(ensure_dataset(args.sim))
        from fgnss.datasets import DATASETS

        args.sets = [*DATASETS[args.sim].solve_sets, *args.sets]  # as the demo solves it
    elif args.dir:
        from fgnss.sources.drive import simulated

        drive = simulated(args.dir)
    elif args.obs and args.truth:
        from fgnss.io.truth import read_truth
        from fgnss.sources.drive import open_files

        drive = open_files(args.obs, args.nav, truth=read_truth(Path(args.truth)), bag=args.bag)
    else:
        ap.error("--sim NAME, --dir FOLDER, or --obs, --nav and --truth")
    print(json.dumps(causal_bound(drive, args.sets, args.method, args.every), indent=2))


def causal_bound(
    drive: Any, sets: list[str], method: str = "fgo", every: int = 1
) -> dict[str, Any]:
    """The batch `method`, its causal bound and the online modes on `drive` (with truth):
    3D MAE at every `every`-th epoch with truth, and each one's ratio to the batch and to
    the bound."""
    import fgnss.graph.solve as graph_solve
    from fgnss.config import load_config
    from fgnss.gnss.frames import geodetic_to_ecef
    from fgnss.pipeline import run_solve

    gated = method.endswith("-ne")
    online = ["isam2-ne", "fixed-lag-ne"] if gated else ["isam2", "fixed-lag"]
    cfg = load_config(None, ["output.report=false", "graph.covariance=false", *sets])
    full = graph_solve.solve_batch_graph
    picked: list[int] = []

    def prefix_solves(inputs: Any, cfg_: Any, n_clk: int, *a: Any, **kw: Any) -> Any:
        run = full(inputs, cfg_, n_clk, *a, **kw)
        for k in picked:
            sub = replace(
                inputs,
                epochs=inputs.epochs[: k + 1],
                robust_masks=inputs.robust_masks[: k + 1],
                tdcp=None if inputs.tdcp is None else inputs.tdcp[: k + 1],
            )
            run.x_m[k] = full(sub, cfg_, n_clk, *a, **kw).x_m[k]
        return run

    err: dict[str, np.ndarray] = {}
    with tempfile.TemporaryDirectory() as tmp:
        res = run_solve(drive, cfg, [method, *online], Path(tmp) / "all")
        assert drive.truth is not None
        x_true = geodetic_to_ecef(drive.truth.at(res.batch.t_ns))
        has = np.flatnonzero(np.all(np.isfinite(x_true), axis=1))
        picked += has[::every].tolist()
        for m in (method, *online):
            err[m] = np.linalg.norm(res.methods[m].sol.x_ecef_m - x_true, axis=1)
        inputs_of = graph_solve.drive_inputs

        def causal_inputs(*a: Any, **kw: Any) -> Any:  # stops as the online modes see them
            return inputs_of(*a, **{**kw, "causal": True})

        graph_solve.solve_batch_graph = prefix_solves  # type: ignore[assignment]
        graph_solve.drive_inputs = causal_inputs
        try:
            bound = run_solve(drive, cfg, [method], Path(tmp) / "bound")
        finally:
            graph_solve.solve_batch_graph = full
            graph_solve.drive_inputs = inputs_of
        x_bound = bound.methods[method].sol.x_ecef_m
        err["causal_bound"] = np.linalg.norm(x_bound - x_true, axis=1)
    at = np.array(picked)
    ok = np.all([np.isfinite(e[at]) for e in err.values()], axis=0)
    mae = {m: float(np.mean(e[at][ok])) for m, e in err.items()}
    return {
        "epochs": int(ok.sum()),
        "mae_3d_m": {m: round(v, 3) for m, v in mae.items()},
        "vs_batch": {m: round(v / mae[method], 3) for m, v in mae.items()},
        "vs_bound": {m: round(v / mae["causal_bound"], 3) for m, v in mae.items()},
    }


if __name__ == "__main__":
    main()
