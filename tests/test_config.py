from pathlib import Path

import pytest

from fgnss.config import Config, dump_config, load_config
from fgnss.errors import ConfigError


def test_defaults_and_presets() -> None:
    cfg = load_config()
    assert cfg.gnss.systems == ["G", "C"] and cfg.gnss.elevation_mask_deg == 20.0
    assert cfg.gnss.weighting == "paper" and cfg.gating.detector == "bus+map"  # issue 16
    paper = load_config("paper")
    assert paper.gating.detector == "bus"
    assert paper.gnss.snr_threshold_dbhz == 45.0 and paper.gating.theta_thres_deg == 5.0
    assert paper.gnss.paper_weight.A == 32.0 and paper.gnss.paper_weight.F_dbhz == 10.0
    # the packaged default equals the models' own defaults: the YAML documents, not overrides
    assert load_config().model_dump() == Config().model_dump()


def test_set_overrides_parse_yaml() -> None:
    cfg = load_config(
        None, ["gnss.systems=[G]", "gnss.elevation_mask_deg=15", "gnss.codes.C=[C1I]"]
    )
    assert cfg.gnss.systems == ["G"] and cfg.gnss.elevation_mask_deg == 15.0
    assert cfg.gnss.codes["C"] == ["C1I"] and cfg.gnss.codes["G"][0] == "C1C"


def test_unknown_key_names_the_closest() -> None:
    with pytest.raises(
        ConfigError,
        match=r"unknown config key 'gnss.elevaton_mask_deg'; "
        r"did you mean 'gnss.elevation_mask_deg'",
    ):
        load_config(None, ["gnss.elevaton_mask_deg=10"])


def test_bad_value_names_key_and_type(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"config key 'gnss\.weighting'"):
        load_config(None, ["gnss.weighting=magic"])
    p = tmp_path / "c.yaml"
    p.write_text("gnss:\n  wieghting: unit\n")
    with pytest.raises(
        ConfigError,
        match=r"c\.yaml: unknown config key 'gnss.wieghting'; did you mean 'gnss.weighting'",
    ):
        load_config(p)


def test_dump_round_trip(tmp_path: Path) -> None:
    cfg = load_config(None, ["gnss.systems=[G,E]"])
    p = tmp_path / "resolved.yaml"
    p.write_text(dump_config(cfg))
    assert load_config(p).model_dump() == cfg.model_dump()


def test_configuration_reference_is_current() -> None:
    """docs/configuration.md is what tools/gen_config_docs.py makes of the models, and every
    key has a meaning."""
    from fgnss.config_docs import config_reference

    doc = Path(__file__).resolve().parent.parent / "docs" / "configuration.md"
    text = config_reference()
    assert doc.read_text() == text + "\n", "run: python tools/gen_config_docs.py"
    rows = [ln for ln in text.splitlines() if ln.startswith("| `")]
    assert len(rows) > 80
    assert not [r for r in rows if r.rstrip().endswith("|  |")]


@pytest.mark.parametrize("name", ["default", "paper", "rtklib", "urbannav", "online", "kumar"])
def test_every_preset_loads(name: str) -> None:
    cfg = load_config(name)
    assert cfg.output.methods
    if name == "urbannav":  # the UrbanNav-HK extrinsics (docs/urbannav.md)
        assert cfg.extrinsics.antenna_xyz_m == (-0.86, 0.0, 0.31)
        assert cfg.extrinsics.lidar_xyz_m == (0.0, 0.0, 0.28)


@pytest.mark.parametrize(
    "assignment,message",
    [
        ("gnss.elevation_mask_deg=95", "less than or equal to 90"),
        ("gnss.elevation_mask_deg=-1", "greater than or equal to 0"),
        ("gnss.sigma0_m=0", "greater than 0"),
        ("gnss.sigma0_m=.inf", "finite number"),
        ("graph.doppler_sigma_mps=.nan", "finite number"),
        ("solver.max_iter=0", "greater than or equal to 1"),
        ("solver.max_gdop=-3", "greater than 0"),
        ("graph.lag_s=0", "greater than 0"),
        ("gnss.chi2_alpha=1.5", "less than 1"),
        ("gnss.systems=[]", "at least 1 item"),
        ("output.methods=[]", "at least 1 item"),
        ("gnss.exclude=[G5]", "gnss.exclude.0"),
        ("gnss.exclude=[X01]", "should match pattern"),
    ],
)
def test_values_out_of_range_are_errors_naming_the_key(assignment: str, message: str) -> None:
    key = assignment.split("=")[0]
    with pytest.raises(ConfigError, match=message) as err:
        load_config(None, [assignment])
    assert f"'{key}" in str(err.value)


def test_yaml_alias_bomb_is_refused_quickly(tmp_path: Path) -> None:
    import time

    lines = ["a: &a [x, x, x, x, x, x, x, x, x, x]"]
    for prev, cur in zip("abcdefgh", "bcdefghi", strict=True):
        lines.append(f"{cur}: &{cur} [" + ", ".join([f"*{prev}"] * 10) + "]")
    bomb = tmp_path / "bomb.yaml"
    bomb.write_text("\n".join(lines) + "\n")
    assert bomb.stat().st_size < 1200
    t0 = time.perf_counter()
    with pytest.raises(ConfigError, match="expands to more than"):
        load_config(bomb)
    with pytest.raises(ConfigError, match="expands to more than"):  # the same as one --set
        load_config(None, ["gnss.codes={" + ", ".join(lines) + "}"])
    assert time.perf_counter() - t0 < 2.0


def test_presets_before_paths_and_a_wrong_preset_lists_them(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / "rtklib").mkdir()
    monkeypatch.chdir(tmp_path)
    assert load_config("rtklib").gnss.compat == "rtklib"
    with pytest.raises(
        ConfigError, match="presets: default, kumar, online, paper, rtklib, urbannav"
    ):
        load_config("rtklibb")
    with pytest.raises(ConfigError, match="a folder, not a YAML file"):
        load_config("rtklib/")
    (tmp_path / "bin.yaml").write_bytes(bytes(range(256)))
    with pytest.raises(ConfigError, match="not a text"):
        load_config(tmp_path / "bin.yaml")


def test_long_values_are_cut_in_messages() -> None:
    for value in ("9" * 5000, "x" * 5000):  # an integer Python refuses to build; a long string
        with pytest.raises(ConfigError) as err:
            load_config(None, ["gnss.elevation_mask_deg=" + value])
        assert len(str(err.value)) < 400
