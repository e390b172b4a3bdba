#!/usr/bin/env python3
r"""Do the reported σ mean what they say? Per method and axis (E, N, U): the share of epochs
whose error lies within 3σ (RTKLIB users expect 93-97 %) and the median 3σ over the median
|error| (≤ 4: σ that follow the errors rather than bound them from far above).

    python tools/sigma_coverage.py                      # tst2019 + the simulated drives
    python tools/sigma_coverage.py --drive tst2019 --methods fgo,isam2,fixed-lag
    python tools/sigma_coverage.py --drive hk_drive_dynamic --set graph.tdcp=true

tst2019 is read from ../shared/data (or $FGNSS_DATA); the simulated drives are the embedded
datasets (generated on first use), solved with the demo's bus-ray detector.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

SIM_DRIVES = ["hk_drive_dynamic", "busstop_static", "canyon_drive"]


def drive_of(name: str) -> tuple[Any, list[str]]:
    """The Drive and its configuration overrides."""
    if name == "tst2019":
        from fgnss.io.truth import read_truth
        from fgnss.sources.drive import open_files

        d = Path(os.environ.get("FGNSS_DATA", REPO.parent / "shared" / "data")) / "tst2019"
        drive = open_files(d / "COM3_190428_124409.obs", [d / "hksc1180.19n", d / "hksc1180.19b"],
                           truth=read_truth(d / "groundTruth_TST.csv"))  # fmt: skip
        return drive, []
    from fgnss.datasets import DATASETS, ensure_dataset
    from fgnss.sources.drive import simulated

    return simulated(ensure_dataset(name), name), ["gating.detector=bus-ray",
                                                   *DATASETS[name].solve_sets]  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--drive", action="append", help="tst2019 or an embedded dataset")
    ap.add_argument("--methods", help="default: fgo (tst2019), fgo,fgo-ne (simulated)")
    ap.add_argument("--set", dest="sets", action="append", default=[])
    args = ap.parse_args()

    from fgnss.config import load_config
    from fgnss.eval.metrics import enu_errors, sigma_calibration
    from fgnss.outputs import truth_at_epochs
    from fgnss.pipeline import run_solve

    out: dict[str, Any] = {}
    for name in args.drive or ["tst2019", *SIM_DRIVES]:
        drive, sets = drive_of(name)
        methods = (args.methods or ("fgo" if name == "tst2019" else "fgo,fgo-ne")).split(",")
        cfg = load_config(None, [*sets, "output.report=false", *args.sets])
        with tempfile.TemporaryDirectory() as tmp:
            res = run_solve(drive, cfg, methods, Path(tmp) / "run")
        llh = truth_at_epochs(drive.truth, res.batch, cfg)
        assert llh is not None, f"{name}: no truth"
        out[name] = {
            m: sigma_calibration(enu_errors(r.sol.x_ecef_m, llh), r.sol.cov_ecef_m2, llh)
            for m, r in res.methods.items()
        }
        print(json.dumps({name: out[name]}), flush=True)


if __name__ == "__main__":
    main()
