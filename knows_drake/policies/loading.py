"""One name -> one VLA backend, for the run command, the benchmarks and notebooks.

    house                              the house VLA shipped in the package
    runs/house_vla/policy              a house-VLA checkpoint folder (config.json + safetensors)
    /ckpt/pi05_libero_finetuned        a lerobot pi0.5 checkpoint folder (config.json type pi05)
    lerobot/pi05_libero_finetuned      a hub id (lerobot's cache, or a download where allowed)
    ws://localhost:8000                a policy server speaking openpi's protocol

Every backend satisfies knows_drake.policies.interface.Policy. The loader sits above the
backends: none of them imports it.
"""

from __future__ import annotations

import functools
import hashlib
import json
import re
from pathlib import Path

from knows_drake.policies.pi05_config import PI05_ATTENTION_KERNELS, PI05_COMPILE_MODES
from knows_drake.policies.remote import RemotePolicy

VLA_KINDS = ("house", "pi05", "remote")
# Per VLA backend: (actions executed per chunk, rendered image size) unless given. openpi runs
# pi0.5 with 5 of 10; the house VLA executes its whole chunk of 8, which succeeded at least as
# often as 2, 4 or 6 (benchmarks/RESULTS.md, "actions per chunk").
VLA_DEFAULTS = {"house": (8, 128), "pi05": (5, 224), "remote": (5, 224)}
_HUB_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+$")


def vla_kind(name: str) -> str | None:
    """'house', 'pi05' or 'remote' for a name `load_vla` accepts, else None."""
    if name == "house":
        return "house"
    if name.startswith(("ws://", "wss://")):
        return "remote"
    path = Path(name)
    if path.is_dir():
        config = path / "config.json"
        if not config.is_file():
            return None
        try:
            record = json.loads(config.read_text())
        except (OSError, ValueError):
            return None
        if isinstance(record, dict) and record.get("type") == "pi05":
            return "pi05"
        if isinstance(record, dict) and "config" in record:
            return "house"
        return None
    if _HUB_ID.match(name):
        return "pi05"  # lerobot/pi05_libero_finetuned and the like
    return None


def house_attention_unit(name: str) -> tuple[int, int] | None:
    """The (layer, head) that head selection wrote into house-VLA checkpoint `name` ('house':
    the shipped one), or None when it has none (read from config.json, no model built)."""
    from knows_drake.policies.house_vla import CONFIG, SHIPPED_CHECKPOINT  # lazy: torch

    folder = SHIPPED_CHECKPOINT if name == "house" else Path(name)
    config = json.loads((folder / CONFIG).read_text()).get("config", {})
    layer, head = config.get("attention_layer"), config.get("attention_head")
    return None if layer is None or head is None else (int(layer), int(head))


def policy_weights(name: str) -> str | None:
    """The first 12 hex digits of the sha256 of house-VLA checkpoint `name`'s weights ('house':
    the shipped one), recorded in every result row so that rows of two models behind one name
    (a folder retrained in place, or the shipped model across a release) never pass for each
    other; None for other policies, whose name is their identity."""
    if vla_kind(name) != "house":
        return None
    from knows_drake.policies.house_vla import SHIPPED_CHECKPOINT, WEIGHTS  # lazy: torch

    folder = SHIPPED_CHECKPOINT if name == "house" else Path(name)
    path = folder / WEIGHTS
    stat = path.stat()  # the key: a file rewritten in place is hashed again
    return _file_sha256(path, stat.st_mtime_ns, stat.st_size)[:12]


@functools.cache
def _file_sha256(path: Path, _mtime_ns: int, _size: int) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def load_vla(
    name: str,
    *,
    device: str | None = None,
    hooked_layers="all",
    attention: str = "sdpa",
    compile_mode: str = "none",
    local_files_only: bool = False,
):
    """The Policy that `name` names (see the module docstring); ValueError for a name that is
    none of them. `hooked_layers`: the layers whose inputs each chunk carries (for attention
    extraction); `attention`: pi0.5's attention implementation ("sdpa" fused, or "eager");
    `compile_mode`: compiled inference of the house VLA or pi0.5 (PI05_COMPILE_MODES; "none":
    the eager path), warmed up before this returns."""
    if attention not in PI05_ATTENTION_KERNELS:
        raise ValueError(f"attention must be one of {PI05_ATTENTION_KERNELS}, got {attention!r}")
    if compile_mode not in PI05_COMPILE_MODES:
        raise ValueError(f"compile_mode must be one of {PI05_COMPILE_MODES}, got {compile_mode!r}")
    kind = vla_kind(name)
    if compile_mode != "none" and kind not in ("house", "pi05"):
        raise ValueError(f"compile_mode applies to the house VLA and pi0.5 only, not {name!r}")
    if kind == "house":
        from knows_drake.policies.house_vla import load_house_policy  # lazy: torch

        return load_house_policy(
            None if name == "house" else name,
            device=device or "cpu",
            hooked_layers=hooked_layers,
            compile_mode=compile_mode,
        )
    if kind == "pi05":
        import torch

        from knows_drake.policies.pi05 import Pi05Policy  # lazy: lerobot and transformers

        device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        return Pi05Policy.from_pretrained(
            name,
            device=device,
            local_files_only=local_files_only,
            hooked_layers=hooked_layers,
            attention=attention,
            compile_mode=compile_mode,
        )
    if kind == "remote":
        return RemotePolicy(name)
    raise ValueError(
        f"{name!r} names no VLA: give 'house', a house-VLA or pi0.5 checkpoint folder, a hub id "
        "such as lerobot/pi05_libero_finetuned, or a ws:// policy server"
    )


def default_actions_per_chunk(name: str) -> int:
    """Actions the VLA backend of `name` executes from each chunk unless told otherwise."""
    return VLA_DEFAULTS.get(vla_kind(name), VLA_DEFAULTS["house"])[0]


__all__ = [
    "VLA_DEFAULTS",
    "VLA_KINDS",
    "default_actions_per_chunk",
    "house_attention_unit",
    "load_vla",
    "policy_weights",
    "vla_kind",
]
