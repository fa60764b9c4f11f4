"""Model parts every family shares: the autoregressive rollout, the macro-action encoder A_psi,
parameter counts and the no-pickle checkpoint arrays. Imports no family."""
from __future__ import annotations

import json

import numpy as np
import torch
import torch.nn as nn


def autoregressive(step, z0: torch.Tensor, inputs: torch.Tensor) -> torch.Tensor:
    """z0 (B, *S), inputs (B, T, ...) -> [z_1..z_T] (B, T, *S) with z_t = step(z_{t-1}, inputs[:, t-1])."""
    z, out = z0, []
    for t in range(inputs.shape[1]):
        z = step(z, inputs[:, t])
        out.append(z)
    return torch.stack(out, dim=1)


def soft_argmax(logits: torch.Tensor, scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    """logits (B, K, s, s) -> (expected (x, y) per heatmap (B, K, 2), x right, y up, in [-scale,
    scale]; the heatmap's spatial variance (B, K) in the same units squared)."""
    B, K, s, _ = logits.shape
    prob = torch.softmax(logits.flatten(2), dim=2).view(B, K, s, s)
    coords = ((torch.arange(s, dtype=logits.dtype, device=logits.device) + 0.5) / s * 2 - 1) * scale  # pixel centres
    px, py = prob.sum(2), prob.sum(3)  # marginals over columns (x) and rows (-y)
    x, y = (px * coords).sum(-1), -(py * coords).sum(-1)
    spread = (px * coords**2).sum(-1) - x**2 + (py * coords**2).sum(-1) - y**2
    return torch.stack([x, y], dim=-1), spread


class MacroActionEncoder(nn.Module):
    """A_psi: (N, chunk_input_dim) -> (N, macro_dim), LayerNorm'ed; an MLP whose output's first
    macro_dim entries are kept (the released code's `encoder_out` wider than the code)."""

    def __init__(self, chunk_input_dim: int, hidden: tuple, encoder_out: int, macro_dim: int):
        super().__init__()
        layers: list[nn.Module] = []
        d = chunk_input_dim
        for h in hidden:
            layers += [nn.Linear(d, h), nn.ReLU()]
            d = h
        layers.append(nn.Linear(d, encoder_out))
        self.mlp = nn.Sequential(*layers)
        self.macro_dim = macro_dim
        self.norm = nn.LayerNorm(macro_dim)

    def forward(self, chunk: torch.Tensor) -> torch.Tensor:
        return self.norm(self.mlp(chunk)[:, : self.macro_dim])


def count_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


# --- checkpoint: npz of float32 arrays + JSON strings; no pickle ---------------------------

def state_arrays(module: nn.Module, prefix: str = "") -> dict[str, np.ndarray]:
    return {prefix + k: v.detach().cpu().numpy() for k, v in module.state_dict().items()}


def load_state_arrays(module: nn.Module, arrays: dict[str, np.ndarray], prefix: str = "") -> None:
    sd = {k[len(prefix):]: torch.from_numpy(np.array(v)) for k, v in arrays.items() if k.startswith(prefix)}
    module.load_state_dict(sd, strict=True)


def save_model(path, model: nn.Module, meta: dict | None = None) -> None:
    """Weights under 'w/', `model.cfg` and `meta` as JSON strings (np.savez keeps float32 bits; no pickle)."""
    arrays = state_arrays(model, "w/")
    arrays["config_json"] = np.array(model.cfg.to_json())
    arrays["meta_json"] = np.array(json.dumps(meta or {}, sort_keys=True))
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def load_model(path, build) -> tuple[nn.Module, dict]:
    """build(config dict) -> the module; -> (the module with the stored weights, in eval mode; meta)."""
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    model = build(json.loads(str(arrays["config_json"])))
    load_state_arrays(model, arrays, "w/")
    return model.eval(), json.loads(str(arrays["meta_json"]))
