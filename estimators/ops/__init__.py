"""The fused C++ kernels as PyTorch operators (``torch.ops.kalmanbench``).

* :mod:`estimators.ops.library`: builds and loads the library (imports nothing of the
  project's), says whether it is available, frees and poisons its memory pool;
* :mod:`estimators.ops.filters`: the Kalman filter's and the IMM's step and sequence operators;
* :mod:`estimators.ops.kalmannet`: KalmanNet's inference, training and backward operators;
* :mod:`estimators.ops.recursion`: the IMM's whole-sequence recursion and its adjoint.

Each wrapper registers its own fake implementations and autograd formulas when the library
loads (:func:`estimators.ops.library.on_load`). Which estimator runs on them, and when, is
decided in :mod:`estimators.backends`.
"""
