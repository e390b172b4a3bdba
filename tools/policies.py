"""The gating policies side by side on the embedded drives (docs/graph.md's table):
MAE 3D of WLS-EF-NE, FGO-NE, iSAM2-NE, fixed-lag-NE per policy, plus FGO and FGO-GNC
without the gate.

    python tools/policies.py [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from fgnss.datasets import DATASETS, ensure_dataset


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    out_root = args.out or Path(tempfile.mkdtemp(prefix="fgnss-policies-"))
    rows = []
    for name, spec in DATASETS.items():
        d = ensure_dataset(name)
        for policy in ("drop", "robust", "inflate"):
            methods = "wls-ef-ne,fgo-ne,isam2-ne,fixed-lag-ne"
            if policy == "drop":
                methods += ",fgo,fgo-gnc"
            out = out_root / f"{name}-{policy}"
            cmd = [sys.executable, "-m", "fgnss.cli", "solve", "--obs", str(d / "rover.obs")]
            cmd += ["--nav", str(d / "rover.nav"), "--bag", str(d / "drive.bag")]
            cmd += ["--truth", str(d / "truth.csv"), "--methods", methods, "--force"]
            cmd += ["--out", str(out), "--set", "gating.detector=bus-ray"]
            cmd += ["--set", f"gating.policy={policy}", "--set", "output.report=false"]
            for s in spec.solve_sets:
                cmd += ["--set", s]
            r = subprocess.run(cmd, capture_output=True, text=True)
            if r.returncode:
                print(r.stderr, file=sys.stderr)
                return r.returncode
            m = json.loads((out / "metrics.json").read_text())["methods"]
            mae = {k: round(v["mae_3d_m"], 2) for k, v in m.items()}
            rows.append({"drive": name, "policy": policy, "mae_3d_m": mae})
            print(name, policy, mae, flush=True)
    print(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
