"""travpro-train: the training side of travpro (PyTorch).

- `tokens`: frozen Qwen3-VL vision-encoder tokens at layer ℓ for the teacher (`travpro teacher`),
- `student`: the paper's student (frozen DINOv3 + PEFT LoRA, φ = GELU(proj), π and d heads),
- `export`: backbone + LoRA + heads in the layout `travpro convert` reads.
"""

__version__ = "0.1.0"
