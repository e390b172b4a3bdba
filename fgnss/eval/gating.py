"""Gate decisions against the simulator's per-observation labels (labels.csv)."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

BUS_REASONS = {"bus_edge", "edge_beam", "near_edge", "bus_box", "box_margin"}


def _source(label: str, reason: str) -> str:
    """What a gate's label blames: `bus`, `building`, or `` (not NLOS)."""
    if label == "nlos_bus" or (label == "uncertain" and reason.split(":")[0] in BUS_REASONS):
        return "bus"
    if label in ("nlos_building", "uncertain"):
        return "building"
    return ""


def gating_scores(
    satellites_csv: Path, labels_csv: Path, min_el_deg: float = 0.0
) -> dict[str, Any]:
    """The gate's labels in satellites.csv against the simulator's labels.csv, over the
    observations the gate labelled (not `unknown`) at elevation >= `min_el_deg`; `uncertain`
    counts as NLOS and is blamed on a bus or the map by its reason.

    - `precision_bus` / `recall_bus`: the observations blamed on a vehicle against the true
      `nlos_bus` ones (`*_nlos_only`: without the uncertain ones);
    - `precision_building` / `recall_building`: the ones blamed on the static scene, correct
      when truly NLOS (of either kind: a building behind a bus is still NLOS), against the
      true `nlos_building` ones found by either part;
    - `precision_any_nlos` / `recall_any_nlos`: gated or not against NLOS or not."""
    truth: dict[tuple[str, str, str], str] = {}
    with labels_csv.open() as f:
        for r in csv.DictReader(f):
            truth[(f"{float(r['tow_s']):.3f}", r["sys"], r["prn"])] = r["label"]
    n = dict.fromkeys(
        ("obs", "bus", "building", "unc", "tp_b", "fp_b", "tp_bh", "fp_bh", "tp_m", "fp_m",
         "found_m", "tp", "fp", "fn"), 0
    )  # fmt: skip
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
            src = _source(r["label"], r.get("reason", ""))
            n["obs"] += 1
            n["unc"] += r["label"] == "uncertain"
            n["bus"] += t == "nlos_bus"
            n["building"] += t == "nlos_building"
            is_nlos = t != "los"
            n["tp_b"] += src == "bus" and t == "nlos_bus"
            n["fp_b"] += src == "bus" and t != "nlos_bus"
            n["tp_bh"] += r["label"] == "nlos_bus" and t == "nlos_bus"
            n["fp_bh"] += r["label"] == "nlos_bus" and t != "nlos_bus"
            n["tp_m"] += src == "building" and is_nlos
            n["fp_m"] += src == "building" and not is_nlos
            n["found_m"] += bool(src) and t == "nlos_building"
            n["tp"] += bool(src) and is_nlos
            n["fp"] += bool(src) and not is_nlos
            n["fn"] += not src and is_nlos

    def ratio(a: int, b: int) -> float | None:
        return a / b if b else None

    return {
        "observations": n["obs"],
        "nlos_bus": n["bus"],
        "nlos_building": n["building"],
        "predicted_nlos": n["tp"] + n["fp"],
        "uncertain": n["unc"],
        "precision_bus": ratio(n["tp_b"], n["tp_b"] + n["fp_b"]),
        "recall_bus": ratio(n["tp_b"], n["bus"]),
        "precision_bus_nlos_only": ratio(n["tp_bh"], n["tp_bh"] + n["fp_bh"]),
        "recall_bus_nlos_only": ratio(n["tp_bh"], n["bus"]),
        "precision_building": ratio(n["tp_m"], n["tp_m"] + n["fp_m"]),
        "recall_building": ratio(n["found_m"], n["building"]),
        "precision_any_nlos": ratio(n["tp"], n["tp"] + n["fp"]),
        "recall_any_nlos": ratio(n["tp"], n["tp"] + n["fn"]),
    }


def los_only(batch: Any, labels_csv: Path) -> Any:
    """The perfect gate: a copy of an EpochBatch whose observations the simulator labelled
    NLOS (labels.csv, either kind) are left out (reason `nlos_label`)."""
    import dataclasses

    import numpy as np

    nlos: set[tuple[str, str, int]] = set()
    with labels_csv.open() as f:
        for r in csv.DictReader(f):
            if r["label"] != "los":
                nlos.add((f"{float(r['tow_s']):.3f}", r["sys"], int(r["prn"])))
    drop = np.zeros(batch.valid.shape, dtype=bool)
    for e, tow in enumerate(batch.tow_s):
        key = f"{float(tow):.3f}"
        for s in np.flatnonzero(batch.valid[e]):
            drop[e, s] = (key, str(batch.sys[e, s]), int(batch.prn[e, s])) in nlos
    reason = batch.reason.astype("<U32")
    reason[drop] = "nlos_label"
    return dataclasses.replace(batch, valid=batch.valid & ~drop, reason=reason)
