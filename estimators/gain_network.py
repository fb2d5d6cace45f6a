"""KalmanNet's gain network, architecture #2 (Revach et al. 2022): features and hidden states
in, the gain and the new hidden states out (the blocks and sizes: docs/design.md, "KalmanNet").

Example:
    >>> import torch
    >>> net = GainNetwork(state_dim=6, measurement_dim=4)
    >>> features = [torch.zeros(3, 4), torch.zeros(3, 4), torch.zeros(3, 6), torch.zeros(3, 6)]
    >>> hidden = [torch.zeros(3, 36), torch.zeros(3, 36), torch.zeros(3, 16)]
    >>> net(*features, *hidden)[0].shape
    torch.Size([3, 6, 4])
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as nnf

from estimators import backends, keys

M, N = keys.STATE_DIM, keys.MEASUREMENT_DIM


def _linear_relu(n_in: int, n_out: int) -> nn.Sequential:
    # In place: ReLU's backward needs only its output, and a Linear's output is fresh.
    return nn.Sequential(nn.Linear(n_in, n_out), nn.ReLU(inplace=True))


class GainNetwork(nn.Module):
    """KalmanNet architecture #2: three GRUs (Q, Σ, S) and FC1–FC7, the block table of docs/design.md.

    Works on flat batches ``[N, ·]``. ``forward`` returns the gain ``[N, m, n]`` and the new
    hidden states; it keeps nothing on the module.

    Args:
        state_dim: m. measurement_dim: n.
        in_mult: width multiplier of the input layers FC5, FC6, FC7 (the reference's 5).
        out_mult: width multiplier of FC2's hidden layer (the reference's 40).

    Example:
        >>> net = GainNetwork()
        >>> sum(p.numel() for p in net.parameters())
        187788
    """

    def __init__(self, state_dim: int = M, measurement_dim: int = N, in_mult: int = 5, out_mult: int = 40) -> None:
        super().__init__()
        m, n = state_dim, measurement_dim
        self.state_dim, self.measurement_dim = m, n
        self.fc5 = _linear_relu(m, in_mult * m)  # on F4
        self.gru_q = nn.GRUCell(in_mult * m, m * m)
        self.fc6 = _linear_relu(m, in_mult * m)  # on F3
        self.gru_sigma = nn.GRUCell(m * m + in_mult * m, m * m)
        self.fc1 = _linear_relu(m * m, n * n)
        self.fc7 = _linear_relu(2 * n, 2 * n * in_mult)  # on F1 ⊕ F2
        self.gru_s = nn.GRUCell(n * n + 2 * n * in_mult, n * n)
        fc2_in = n * n + m * m
        self.fc2 = nn.Sequential(nn.Linear(fc2_in, out_mult * fc2_in), nn.ReLU(inplace=True), nn.Linear(out_mult * fc2_in, n * m))
        self.fc3 = _linear_relu(n * n + n * m, m * m)
        self.fc4 = _linear_relu(2 * m * m, m * m)

    def forward(
        self,
        obs_diff: Tensor,
        innovation: Tensor,
        evolution_diff: Tensor,
        update_diff: Tensor,
        hidden_q: Tensor,
        hidden_sigma: Tensor,
        hidden_s: Tensor,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Features F1–F4 (normalised) and hidden states in; ``(gain, h_Q, h_Σ, h_S)`` out."""
        # Functional calls on the modules' own parameters: the same arithmetic as calling
        # the modules, without ~26 Python module dispatches per update (the per-step
        # overhead that dominates at small batch).
        hidden_q = _gru(self.gru_q, _dense(self.fc5, update_diff), hidden_q)
        out_sigma = _gru(self.gru_sigma, torch.cat([hidden_q, _dense(self.fc6, evolution_diff)], -1), hidden_sigma)
        in_s = torch.cat([_dense(self.fc1, out_sigma), _dense(self.fc7, torch.cat([obs_diff, innovation], -1))], -1)
        hidden_s = _gru(self.gru_s, in_s, hidden_s)
        fc2_hidden, fc2_out = self.fc2[0], self.fc2[2]
        hidden_fc2 = nnf.linear(torch.cat([out_sigma, hidden_s], -1), fc2_hidden.weight, fc2_hidden.bias).relu_()
        gain = nnf.linear(hidden_fc2, fc2_out.weight, fc2_out.bias)
        # Backward flow: FC4's output, not the Σ-GRU's, is the next h_Σ (the reference).
        out_fc3 = _dense(self.fc3, torch.cat([hidden_s, gain], -1))
        hidden_sigma = _dense(self.fc4, torch.cat([out_sigma, out_fc3], -1))
        return gain.view(-1, self.state_dim, self.measurement_dim), hidden_q, hidden_sigma, hidden_s


def _dense(block: nn.Sequential, x: Tensor) -> Tensor:
    """``block`` = Linear + ReLU, applied functionally (ReLU in place on the fresh output)."""
    linear = block[0]
    return nnf.linear(x, linear.weight, linear.bias).relu_()


def _gru(cell: nn.GRUCell, x: Tensor, hidden: Tensor) -> Tensor:
    """``cell(x, hidden)`` without the module call (the same ATen kernel nn.GRUCell uses)."""
    return torch.gru_cell(x, hidden, cell.weight_ih, cell.weight_hh, cell.bias_ih, cell.bias_hh)


# The kernels (estimators/kernels/kalmannet*.cpp) compute its equations.
backends.register(GainNetwork, ("forward",))
