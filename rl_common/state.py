"""Nested state dicts (model and optimizer states) to safetensors plus JSON, and back.

Tensors go to safetensors; the structure and plain values go to JSON, so
loading never unpickles.
"""

from __future__ import annotations

from operator import attrgetter
from typing import Any

import torch


def flatten_state(obj: Any, prefix: str = "") -> tuple[Any, dict[str, torch.Tensor]]:
    """Split ``obj`` into a JSON-ready structure and a flat ``{name: tensor}`` dict."""
    tensors: dict[str, torch.Tensor] = {}

    def encode(value, name):
        if isinstance(value, torch.Tensor):
            tensors[name] = value.detach().cpu().contiguous()
            return {"tensor": name}
        if isinstance(value, dict):
            return {"dict": [[key, encode(item, f"{name}.{key}")] for key, item in value.items()]}
        if isinstance(value, (list, tuple)):
            items = [encode(item, f"{name}.{i}") for i, item in enumerate(value)]
            return {"list": items, "tuple": isinstance(value, tuple)}
        if value is None or isinstance(value, (bool, int, float, str)):
            return {"value": value}
        raise TypeError(f"cannot store {type(value).__name__} at {name!r} without pickling")

    return encode(obj, prefix), tensors


def unflatten_state(structure: Any, tensors: dict[str, torch.Tensor]) -> Any:
    """Inverse of :func:`flatten_state`."""
    if "tensor" in structure:
        return tensors[structure["tensor"]]
    if "dict" in structure:
        return {key: unflatten_state(item, tensors) for key, item in structure["dict"]}
    if "list" in structure:
        items = [unflatten_state(item, tensors) for item in structure["list"]]
        return tuple(items) if structure["tuple"] else items
    return structure["value"]


def sb3_state(model) -> tuple[Any, dict[str, torch.Tensor]]:
    """An SB3 algorithm's weights and optimizer states, plus the tensors SB3 keeps outside
    any state dict (SAC's ``log_ent_coef``), which ``get_parameters`` leaves out: without
    them a resumed SAC would restart its entropy coefficient at 1."""
    _, variable_names = model._get_torch_save_params()
    variables = {name: attrgetter(name)(model) for name in variable_names}
    return flatten_state({"parameters": model.get_parameters(), "variables": variables})


def restore_sb3_state(model, structure: Any, tensors: dict[str, torch.Tensor]) -> None:
    """Inverse of :func:`sb3_state`; variables are copied in place, so the optimizers keep them."""
    state = unflatten_state(structure, tensors)
    model.set_parameters(state["parameters"], exact_match=True, device=model.device)
    _, variable_names = model._get_torch_save_params()
    if sorted(state["variables"]) != sorted(variable_names):
        raise ValueError(f"the saved state holds the variables {sorted(state['variables'])}; "
                         f"{type(model).__name__} has {sorted(variable_names)}")
    with torch.no_grad():
        for name, value in state["variables"].items():
            attrgetter(name)(model).copy_(value)
