"""Regenerate docs/configuration.md from the config models and configs/default.yaml."""

from pathlib import Path

from fgnss.config_docs import config_reference

if __name__ == "__main__":
    out = Path(__file__).resolve().parent.parent / "docs" / "configuration.md"
    out.write_text(config_reference() + "\n")
    print(f"wrote {out}")
