"""Graph-based Lateral Controller (GLC) network, the paper's Sec. III-B.

    phi_c   = G2O_c(G_c)                                  (GLC_SPEC: 4 current + 4 desired nodes)
    w       = MLP_c((phi_c^desired)^f - (phi_c^current)^f)   (4 M -> 1)
    delta_k = clamp(2 w, -1, 1)  (rad)

**HardTanh.** The paper prints 1 for w > 1, -1 for w < -1, 2w otherwise, which jumps at |w| = 0.5;
we use the continuous reading ``clamp(2 w, -1, 1)`` (see /work/shared/paper/README.md). Its
gradient is 2 inside |w| < 0.5 and 0 beyond (a saturated output does not learn back by itself;
Adam's momentum and the changing inputs move it out in practice).

``GraphLateralController.command(rows, ...)`` is the one place the steering command is computed
from the env's observation (desired point, G_c features, network): the policy and ``GLCLoss`` both
call it.
"""
from __future__ import annotations

from typing import Mapping

import torch
from torch import Tensor, nn

from glc_torchrl.models.g2o import G2O, EdgeType, flatten_nodes
from glc_torchrl.models.graphs import desired_from_td, glc_inputs_from_td, make_glc_spec
from glc_torchrl.models.gvm import make_mlp

__all__ = ["GraphLateralController", "hardtanh2"]


def hardtanh2(w: Tensor) -> Tensor:
    """The continuous reading of the paper's HardTanh: ``clamp(2 w, -1, 1)``."""
    return torch.clamp(2.0 * w, -1.0, 1.0)


class GraphLateralController(nn.Module):
    """GLC: ``forward(x, edge_attr) -> delta [*batch]`` (float32, rad, in [-1, 1]).

    Args:
        hidden_dim, heads, num_layers, out_dim: G2O_c (``out_dim`` = the paper's M_c).
        mlp_hidden, mlp_layers: MLP_c hidden width and number of hidden layers.
        current_to_desired: ``"all"`` (16 edges, default) or ``"same"`` (``make_glc_spec``).
        out_init_scale: the last layer of MLP_c is scaled by this at construction (1 = PyTorch's
            default init; smaller starts the untrained controller near delta = 0).
    """

    def __init__(self, hidden_dim: int = 32, heads: int = 2, num_layers: int = 2, out_dim: int = 16,
                 mlp_hidden: int = 64, mlp_layers: int = 2, current_to_desired: str = "all",
                 out_init_scale: float = 0.1):
        super().__init__()
        self.config = dict(kind="glc", hidden_dim=int(hidden_dim), heads=int(heads), num_layers=int(num_layers),
                           out_dim=int(out_dim), mlp_hidden=int(mlp_hidden), mlp_layers=int(mlp_layers),
                           current_to_desired=str(current_to_desired))
        self.spec = make_glc_spec(current_to_desired)
        self.g2o = G2O(self.spec, hidden_dim, heads, num_layers, out_dim)
        self.mlp = make_mlp(4 * out_dim, mlp_hidden, mlp_layers, 1)
        with torch.no_grad():
            self.mlp[-1].weight.mul_(out_init_scale)
            self.mlp[-1].bias.mul_(out_init_scale)

    def raw(self, x: Mapping[str, Tensor], edge_attr: Mapping[EdgeType, Tensor]) -> Tensor:
        """w = MLP_c(phi_desired^f - phi_current^f): ``[*batch]`` before the HardTanh."""
        phi = self.g2o(x, edge_attr)
        z = flatten_nodes(phi, ("desired",)) - flatten_nodes(phi, ("current",))
        return self.mlp(z).squeeze(-1)

    def forward(self, x: Mapping[str, Tensor], edge_attr: Mapping[EdgeType, Tensor]) -> Tensor:
        return hardtanh2(self.raw(x, edge_attr))

    def command(self, rows: Mapping, t_s: float, desired: str = "algorithm1", lookahead_steps: float = 1.0
                ) -> tuple[Tensor, Tensor]:
        """``(delta [N] float32 rad, Y_d [N, 6])`` for the observation rows (env keys, batch [N]).

        ``desired``/``lookahead_steps``: how Y_d is chosen (``graphs.desired_from_td``).
        """
        y_d = desired_from_td(rows, desired, t_s, lookahead_steps)
        x, ea = glc_inputs_from_td(rows, t_s, spec=self.spec, dtype=torch.float32, desired=y_d)
        return self(x, ea), y_d
