"""What every estimator shares: the schema's keys in and out, validation, one step per call.

An estimator is a :class:`tensordict.nn.TensorDictModuleBase` whose ``forward`` runs one
step for a batch of tracks. Subclasses implement :meth:`Estimator.step` on plain tensors
(the hot path) and name their recurrent ``state_keys``; the base class reads the
tensordict, validates, and writes the outputs back. The module holds parameters only:
the filter state travels in the tensordict, so one instance serves any number of tracks.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor
from torchrl.data import Composite

from estimators import keys
from estimators.validation import check_step_inputs


class Estimator(TensorDictModuleBase):
    """Base class of the schema's estimators (see DESIGN.md, "The schema").

    Args:
        validate: check every step's inputs (cheap; switch off for a trusted hot path).

    Subclasses set ``state_keys`` (the outputs the next step reads back) and
    ``extra_out_keys`` (their own outputs beyond the shared ones), and implement
    :meth:`step` and :meth:`state_spec`.
    """

    state_keys: tuple = ()
    extra_out_keys: tuple = ()

    def __init__(self, validate: bool = True) -> None:
        super().__init__()
        self.validate = validate
        self.in_keys = [*keys.STEP_INPUT_KEYS, *self.state_keys]
        out = [*keys.COMMON_OUTPUT_KEYS]
        out += [k for k in (*self.extra_out_keys, *self.state_keys) if k not in out]
        self.out_keys = out

    def step(
        self,
        z: Tensor,
        R: Tensor,
        mask: Tensor,
        dt: Tensor,
        is_init: Tensor,
        state: dict,
    ) -> dict:
        """One step on plain tensors.

        Args:
            z: ``[*B, P, 4]`` measurement points.
            R: ``[*B, P, 4, 4]`` their covariances.
            mask: ``[*B, P]`` which points are real.
            dt: ``[*B]`` seconds since the previous step (ignored where ``is_init``).
            is_init: ``[*B]`` bool, this step starts the track.
            state: the previous step's ``state_keys`` (absent entries where every track
                starts here).

        Returns:
            A dict from nested key to tensor: every key of ``out_keys``.
        """
        raise NotImplementedError

    def state_spec(self, batch_shape: Sequence[int], dtype, device) -> dict:
        """Leaf specs of this estimator's own outputs beyond the shared ones."""
        return {}

    def output_spec(
        self,
        batch_shape: Sequence[int],
        n_points: int,
        dtype: torch.dtype = torch.float32,
        device=None,
    ) -> Composite:
        """The spec of one step's outputs for ``batch_shape`` tracks and ``n_points`` points."""
        return keys.output_spec(batch_shape, n_points, dtype, device, self.state_spec(batch_shape, dtype, device))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state_keys = self.state_keys
        if self.validate:
            check_step_inputs(tensordict, state_keys)
        state = {k: tensordict.get(k) for k in state_keys if tensordict.get(k, None) is not None}
        outputs = self.step(
            tensordict.get(keys.MEASUREMENT_Z),
            tensordict.get(keys.MEASUREMENT_R),
            tensordict.get(keys.MEASUREMENT_MASK),
            tensordict.get(keys.DT),
            tensordict.get(keys.IS_INIT)[..., 0],
            state,
        )
        for key, value in outputs.items():
            tensordict.set(key, value)
        return tensordict
