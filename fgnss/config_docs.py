"""docs/configuration.md from the config models and the packaged default.yaml's comments
(regenerate: python tools/gen_config_docs.py; a test keeps it current)."""

from __future__ import annotations

import yaml
from pydantic import BaseModel

from fgnss.config import Config, preset_path


def _yaml_comments(text: str) -> dict[str, str]:
    """Inline comments of a commented YAML preset per dotted key (a comment-only line
    indented under a key continues that key's comment)."""
    out: dict[str, str] = {}
    stack: list[tuple[int, str]] = []
    last = ""
    for line in text.splitlines():
        body, _, comment = line.partition("#")
        indent = len(line) - len(line.lstrip())
        if not body.strip():
            if comment.strip() and last and indent > 0:
                out[last] = (out.get(last, "") + " " + comment.strip()).strip()
            continue
        key = body.split(":", 1)[0].strip()
        while stack and stack[-1][0] >= indent:
            stack.pop()
        stack.append((indent, key))
        last = ".".join(k for _, k in stack)
        if comment.strip():
            out[last] = comment.strip()
    return out


def config_reference() -> str:
    """docs/configuration.md: every key of the config models with its type, default and
    the comment of the packaged default.yaml (regenerate: python tools/gen_config_docs.py)."""
    comments = _yaml_comments(preset_path("default").read_text())
    lines = [
        "# Configuration reference",
        "",
        "Generated from the config models (`fgnss/config*.py`) and the comments of",
        "`configs/default.yaml` by `python tools/gen_config_docs.py`; a test keeps it current.",
        "Override any key with `--set key=value` (YAML value) or a YAML file (`--config`).",
        "",
    ]

    def code_comments(model: type[BaseModel]) -> dict[str, str]:
        import inspect
        import re

        out: dict[str, str] = {}
        cur = ""
        for line in inspect.getsource(model).splitlines():
            m = re.match(r"    (\w+):", line)  # a field (its comment may end a wrapped line)
            if m:
                cur = m.group(1)
            code_part, hash_, comment = line.partition("#")
            if hash_ and cur and code_part.strip() and cur not in out:
                out[cur] = comment.strip()
        return out

    def walk(model: type[BaseModel], prefix: str) -> None:
        code = code_comments(model)
        rows: list[str] = []
        subs: list[tuple[str, type[BaseModel]]] = []
        defaults = model().model_dump(mode="json")
        for name, f in model.model_fields.items():
            key = f"{prefix}{name}"
            ann = f.annotation
            if isinstance(ann, type) and issubclass(ann, BaseModel):
                subs.append((key, ann))
                continue
            default = defaults[name]
            typ = ann.__name__ if isinstance(ann, type) else str(ann)
            typ = typ.replace("typing.", "").replace("Literal", "one of ")
            typ = typ.replace("|", "\\|")
            dflt = (
                yaml.safe_dump(default, default_flow_style=True, width=10**6)
                .strip()
                .removesuffix("...")
            )
            desc = (comments.get(key) or code.get(name, "")).replace("|", "\\|")
            rows.append(f"| `{key}` | {typ} | `{dflt.strip()}` | {desc} |")
        if rows:
            lines.extend([f"## `{prefix.rstrip('.')}`", ""])
            doc = (model.__doc__ or "").strip().split("\n\n")[0].replace("\n", " ")
            if doc and not doc.startswith("!!"):
                lines.extend([doc, ""])
            lines.extend(["| key | type | default | meaning |", "|---|---|---|---|", *rows, ""])
        for key, sub in subs:
            walk(sub, key + ".")

    walk(Config, "")
    return "\n".join(lines)
