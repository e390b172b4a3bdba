"""The paper's epoch baselines on tst2019 with and without FDE (`gnss.fde: raim`), against
the SPAN truth: the table in docs/gnss.md.

    python tools/fde_table.py        # ../shared/data or $FGNSS_DATA
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from fgnss.config import load_config
from fgnss.gnss.observables import prepare_epochs
from fgnss.gnss.rinex import read_obs
from fgnss.gnss.rinex_nav import read_navs
from fgnss.io.truth import read_truth
from fgnss.outputs import evaluate_methods
from fgnss.pipeline import solve_batch


def main() -> None:
    env = os.environ.get("FGNSS_DATA")
    root = Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"
    t = root / "tst2019"
    if not t.is_dir():
        sys.exit(f"{t} not found: set $FGNSS_DATA")
    obs = read_obs(t / "COM3_190428_124409.obs")
    nav = read_navs([t / "hksc1180.19n", t / "hksc1180.19b"])
    truth = read_truth(t / "groundTruth_TST.csv")
    head = ["method", "FDE", "MAE 3D m", "RMS H m", "p95 H m", "availability %",
            "mean excluded", "chi2_fail left"]  # fmt: skip
    print("| " + " | ".join(head) + " |")
    print("|---|---|---|---|---|---|---|---|")
    for fde in ("none", "raim"):
        cfg = load_config(None, ["gnss.systems=[G,C]", f"gnss.fde={fde}"])
        b = prepare_epochs(obs, nav, cfg.gnss)
        res = solve_batch(b, cfg, ["ls", "ls-ef", "wls-ef"])
        for m, v in evaluate_methods(b, res, truth, 1.5).items():
            n_fail = int((res[m].sol.status == "chi2_fail").sum())
            print(
                f"| {m} | {fde} | {v['mae_3d_m']:.2f} | {v['rmse_h_m']:.2f} | {v['p95_h_m']:.2f} | "
                f"{v['availability'] * 100:.1f} | {v['mean_excluded']:.2f} | {n_fail} |"
            )


if __name__ == "__main__":
    main()
