"""Weight initialisation of every layer of the agent (`agent.init`).

"glorot" (the default): DreamerV2's, which is Keras's default for its Dense and Conv2D layers:
Glorot-uniform weights (variance 2 / (fan_in + fan_out)) and zero biases, output layers included.
"torch": PyTorch's own defaults (kaiming-uniform with a = sqrt(5), i.e. variance 1 / (3 fan_in), and
uniform biases). Measured on real reacher frames at learn_small (docs/results.md): with
PyTorch's defaults each layer shrinks its input and the uniform biases add a constant, so the
posterior's image term varies 0.045 times as much as its h term and the NCE gradient reaching its
image layer is 6e-8 a parameter, below Adam's eps; Glorot with zero biases gives 0.20 and 20x the
gradient.

Layers that set their own start (the contrastive head's linear dynamics start at A = I, B = 0) mark
themselves with `keep_init = True` and are left alone; LayerNorms keep (1, 0).
"""

from __future__ import annotations

from torch import nn

from mvd_pipeline.errors import UserError

INITS = ("glorot", "torch")
_LAYERS = (nn.Linear, nn.Conv2d, nn.ConvTranspose2d)


def initialise(module: nn.Module, scheme: str) -> None:
    """Re-initialise every linear and convolution layer inside `module` by `scheme` (see INITS)."""
    if scheme not in INITS:  # a recipe value (--set reaches it)
        raise UserError(f"unknown agent.init {scheme!r}; known: {', '.join(INITS)}")
    if scheme == "torch":
        return  # the layers' constructors already did
    for layer in module.modules():
        if isinstance(layer, _LAYERS) and not getattr(layer, "keep_init", False):
            nn.init.xavier_uniform_(layer.weight)
            if layer.bias is not None:
                nn.init.zeros_(layer.bias)
