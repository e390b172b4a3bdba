"""Embedded datasets: simulated drives regenerated deterministically on first use and cached.

The cache lives in `datasets/cache/` of the source tree (or `$FGNSS_CACHE`); its folder name
carries a hash of the scenario, the seed and the fgnss version, so a change regenerates.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fgnss import __version__
from fgnss.errors import FgnssError
from fgnss.sim.scenario import Scenario, load_scenario

REPO = Path(__file__).resolve().parent.parent
SIM_MODEL_VERSION = 4  # bump when the simulator's output for a given scenario changes


@dataclass(frozen=True)
class DatasetSpec:
    name: str
    preset: str
    seed: int
    duration_s: float
    overrides: tuple[tuple[str, Any], ...] = ()
    description: str = ""
    solve_sets: tuple[str, ...] = ()  # config overrides to process it (e.g. a static mount)
    demo: bool = True  # solved by `fgnss demo` (the paper's comparison)

    def scenario(self) -> Scenario:
        sc = load_scenario(self.preset, self.duration_s)
        data = sc.model_dump()
        for dotted, value in self.overrides:
            node = data
            *head, last = dotted.split(".")
            for h in head:
                node = node[h]
            node[last] = value
        data["name"] = self.name
        return Scenario.model_validate(data)


DATASETS = {
    "busstop_static": DatasetSpec(
        "busstop_static",
        "static_busstop",
        3,
        300.0,
        (("lidar.rate_hz", 1.0),),
        "the paper's static experiment: antenna at a bus stop, a double-decker always beside it",
        ("lidar.ego_box_m=[0,0,0,0]", "lidar.min_range_m=0.3"),
    ),
    "hk_drive_dynamic": DatasetSpec(
        "hk_drive_dynamic",
        "dynamic_drive",
        4,
        300.0,
        (("lidar.rate_hz", 1.0),),
        "a 300 s Hong Kong-style drive with buses in both directions and at stops",
    ),
    "canyon_drive": DatasetSpec(
        "canyon_drive",
        "narrow_canyon",
        5,
        200.0,
        (("lidar.rate_hz", 1.0),),
        "a 200 s drive through a narrow canyon: 22 m facade to facade, 20-60 m towers at the "
        "kerb, where building NLOS dominates",
        ("gating.detector=bus+map",),
        demo=False,  # the map gate's drive: `dataset: canyon_drive` in a sweep manifest
    ),
}


def cache_root() -> Path:
    return Path(os.environ.get("FGNSS_CACHE", REPO / "datasets" / "cache"))


def dataset_key(spec: DatasetSpec) -> str:
    blob = json.dumps(
        [spec.scenario().model_dump(mode="json"), spec.seed, __version__, SIM_MODEL_VERSION],
        sort_keys=True,
    )
    return f"{spec.name}-{hashlib.sha256(blob.encode()).hexdigest()[:10]}"


def ensure_dataset(name: str, progress: bool = False) -> Path:
    """The folder of an embedded dataset, generating it on first use."""
    from fgnss.io.results import prepare_out_dir
    from fgnss.sim.run import simulate

    if name not in DATASETS:
        raise FgnssError(f"unknown dataset {name!r}; available: {', '.join(DATASETS)}")
    spec = DATASETS[name]
    path = cache_root() / dataset_key(spec)
    if (path / "scene.json").exists():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    # one generator per machine: parallel sweep workers wait for the first one's files
    with open(path.with_name(path.name + ".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if (path / "scene.json").exists():
            return path
        tmp = path.with_name(path.name + ".part")
        if tmp.exists():
            shutil.rmtree(tmp)
        with prepare_out_dir(tmp, kind="drive"):  # a folder of inputs, marked as one
            simulate(spec.scenario(), spec.seed, tmp, progress=progress)
        tmp.replace(path)
    return path
