"""The TravPro student: frozen DINOv3 + PEFT LoRA (q, k, v, o), patch tokens adaptive-average-pooled to
the grid, φ = GELU(proj(·)), π = σ(nonground(φ)), d = preference(φ)."""

from __future__ import annotations

import os

import torch
import torch.nn as nn
import torch.nn.functional as F

LORA_TARGETS = ["q_proj", "k_proj", "v_proj", "o_proj"]
HEAD_NAMES = ["proj.weight", "proj.bias", "nonground.weight", "nonground.bias", "preference.weight", "preference.bias"]


def resolve_backbone(backbone: str) -> str:
    """A local save_pretrained directory, or a Hugging Face hub id resolved to its local snapshot."""
    if os.path.isdir(backbone):
        return os.path.abspath(backbone)
    if os.path.exists(backbone):
        raise ValueError(f"--backbone {backbone}: not a directory (a DINOv3ViTModel save_pretrained dir)")
    from huggingface_hub import snapshot_download

    return snapshot_download(backbone, allow_patterns=["*.json", "*.safetensors"])


def load_backbone(path: str):
    from transformers import DINOv3ViTConfig, DINOv3ViTModel

    cfg_file = os.path.join(path, "config.json")
    if not os.path.isfile(cfg_file):
        raise ValueError(f"{path}: no config.json (expected a DINOv3ViTModel save_pretrained directory)")
    cfg = DINOv3ViTConfig.from_pretrained(path)
    if cfg.model_type != "dinov3_vit":
        raise ValueError(f"{path}: model_type {cfg.model_type!r}, expected 'dinov3_vit'")
    model = DINOv3ViTModel.from_pretrained(path, dtype=torch.float32)
    return model


class Student(nn.Module):
    def __init__(self, backbone, cdim: int, grid: tuple[int, int], lora_rank: int, lora_alpha: float):
        super().__init__()
        from peft import LoraConfig, get_peft_model

        for p in backbone.parameters():
            p.requires_grad_(False)
        cfg = backbone.config
        self.patch = cfg.patch_size
        self.registers = cfg.num_register_tokens
        self.grid = tuple(grid)
        self.net = get_peft_model(
            backbone,
            LoraConfig(r=lora_rank, lora_alpha=lora_alpha, target_modules=list(LORA_TARGETS), lora_dropout=0.0),
        )
        d = cfg.hidden_size
        self.proj = nn.Linear(d, cdim)
        self.nonground = nn.Linear(cdim, 1)
        self.preference = nn.Linear(cdim, 1)

    def train(self, mode: bool = True):
        """The backbone stays in eval mode while LoRA and the heads train: DINOv3's training-time RoPE
        augmentation (pos_embed_rescale, jitter, shift) and any dropout/drop-path stay off, so training sees the
        deterministic features that inference (and travpro) computes."""
        super().train(mode)
        self.net.eval()
        return self

    def lora_parameters(self):
        return [p for n, p in self.named_parameters() if p.requires_grad and "lora_" in n]

    def head_parameters(self):
        return [*self.proj.parameters(), *self.nonground.parameters(), *self.preference.parameters()]

    def trainable_state(self) -> dict[str, torch.Tensor]:
        return {n: p.detach().cpu().clone() for n, p in self.named_parameters() if p.requires_grad}

    def load_trainable_state(self, state: dict[str, torch.Tensor]):
        params = dict(self.named_parameters())
        want = {n for n, p in params.items() if p.requires_grad}
        if set(state) != want:
            missing, extra = sorted(want - set(state)), sorted(set(state) - want)
            raise ValueError(f"checkpoint does not fit this student (missing {missing[:3]}, unexpected {extra[:3]})")
        with torch.no_grad():
            for n, v in state.items():
                if params[n].shape != v.shape:
                    raise ValueError(f"checkpoint: {n} has shape {list(v.shape)}, expected {list(params[n].shape)}")
                params[n].copy_(v)

    def heads_state(self) -> dict[str, torch.Tensor]:
        return {
            "proj.weight": self.proj.weight,
            "proj.bias": self.proj.bias,
            "nonground.weight": self.nonground.weight,
            "nonground.bias": self.nonground.bias,
            "preference.weight": self.preference.weight,
            "preference.bias": self.preference.bias,
        }

    def pooled(self, pixel_values: torch.Tensor) -> torch.Tensor:
        """Patch tokens of the backbone's last_hidden_state pooled to the grid: [B, h, w, D]."""
        b, _, hh, ww = pixel_values.shape
        if hh % self.patch or ww % self.patch:
            raise ValueError(f"input {hh}x{ww} is not a multiple of the patch size {self.patch}")
        last = self.net(pixel_values=pixel_values).last_hidden_state
        hp, wp = hh // self.patch, ww // self.patch
        x = last[:, 1 + self.registers :, :]
        x = x.transpose(1, 2).reshape(b, last.shape[-1], hp, wp)
        return F.adaptive_avg_pool2d(x, self.grid).permute(0, 2, 3, 1)

    def forward(self, pixel_values: torch.Tensor):
        """→ (non-ground logits, d, φ): [B, h, w], [B, h, w], [B, h, w, C′]; π = sigmoid(logits)."""
        phi = F.gelu(self.proj(self.pooled(pixel_values)))
        return self.nonground(phi)[..., 0], self.preference(phi)[..., 0], phi
