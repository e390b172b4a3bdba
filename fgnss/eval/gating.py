"""Gate decisions against the simulator's per-observation labels (labels.csv)."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any


def gating_scores(
    satellites_csv: Path, labels_csv: Path, min_el_deg: float = 0.0
) -> dict[str, Any]:
    """Precision/recall of `nlos` (uncertain counted as nlos) for `nlos_bus` observations, and
    for any NLOS, over observations the gate labelled (elevation >= min_el_deg)."""
    truth: dict[tuple[str, str, str], str] = {}
    with labels_csv.open() as f:
        for r in csv.DictReader(f):
            truth[(f"{float(r['tow_s']):.3f}", r["sys"], r["prn"])] = r["label"]
    tp = fp = fn = tn = 0
    tp_any = fp_any = fn_any = 0
    n_unc = 0
    tp_h = fp_h = 0
    with satellites_csv.open() as f:
        for r in csv.DictReader(f):
            if (
                r["label"] in ("unknown", "")
                or r["el_deg"] == "nan"
                or float(r["el_deg"]) < min_el_deg
            ):
                continue
            t = truth.get((f"{float(r['tow_s']):.3f}", r["sys"], r["prn"]))
            if t is None:
                continue
            pred = r["label"] in ("nlos", "uncertain")
            n_unc += r["label"] == "uncertain"
            bus = t == "nlos_bus"
            anyn = t != "los"
            tp += pred and bus
            fp += pred and not bus
            fn += (not pred) and bus
            tn += (not pred) and not bus
            hard = r["label"] == "nlos"
            tp_h += hard and bus
            fp_h += hard and not bus
            tp_any += pred and anyn
            fp_any += pred and not anyn
            fn_any += (not pred) and anyn

    def ratio(a: int, b: int) -> float | None:
        return a / b if b else None

    return {
        "observations": tp + fp + fn + tn,
        "nlos_bus": tp + fn,
        "predicted_nlos": tp + fp,
        "uncertain": n_unc,
        "precision_bus": ratio(tp, tp + fp),
        "recall_bus": ratio(tp, tp + fn),
        "precision_bus_nlos_only": ratio(tp_h, tp_h + fp_h),
        "recall_bus_nlos_only": ratio(tp_h, tp + fn),
        "precision_any_nlos": ratio(tp_any, tp_any + fp_any),
        "recall_any_nlos": ratio(tp_any, tp_any + fn_any),
    }
