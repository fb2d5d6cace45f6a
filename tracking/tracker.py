"""A batched multi-target tracker: gate, GNN, update, M-of-N confirmation, deletion, births.

Per scan (:meth:`Tracker.step`), on plain tensors over all tracks at once:

1. every track predicted once (:func:`~tracking.gating.predict_tracks`), gated
   (:func:`~tracking.gating.gate`) and assigned (:func:`~tracking.association.gnn`);
2. each assigned track updated with its detection from that prior (:func:`~tracking.updates.update_tracks`,
   the filter's own ``update``: no second prediction), the others keep their prior (a miss);
3. management: a track is *tentative* until it has ``confirm_hits`` hits among its last
   ``confirm_window`` scans (M-of-N), then *confirmed*; a tentative track that can no longer
   reach M within its first N scans is deleted, a confirmed one after ``max_misses``
   consecutive misses. With ``confirm_window=None`` a track is confirmed at its M-th hit
   (its start counts as one) and a tentative one deleted after ``tentative_misses``
   consecutive misses;
   Under PDA or JPDA (``association="pda" | "jpda"``: every gated detection weighs in,
   :mod:`tracking.probabilistic`) a track is hit where its gate holds a detection, and of two
   tracks that share a detection and lie within the gate of each other the one with fewer
   updates is deleted (two tracks on one object would otherwise never part);
4. every detection no track took starts a tentative track (:func:`~tracking.updates.start_tracks`: the filter's
   start from one measurement, as its step starts a track) with the next free id. Ids are
   never reused.

Association is one GNN over all tracks (``confirmed_first=False``), or confirmed tracks first
and the tentative ones on the detections they left; its cost is the sum of squared distances
with the most pairs first (``association="most_pairs"``), or the sum of Mahalanobis distances
with a miss costing the gate's (``"least_distance"``). ``confirm_window=None``,
``confirmed_first=True`` and ``"least_distance"`` are the logic of Stone Soup's
``MultiTargetTracker`` with a ``MultiMeasurementInitiator``, ``GNNWith2DAssignment``, a
``DistanceHypothesiser`` and ``UpdateTimeStepsDeleter``s (``benchmarks/bench_tracking.py
--stonesoup`` runs both on the same scans).

The tracker holds its settings only; the tracks (:class:`Tracks`) go in and come out of each
step, so a pipeline keeps, copies or discards them as it likes.

Example:
    >>> import torch
    >>> from estimators import KalmanFilter
    >>> tracker = Tracker(KalmanFilter(), confirm_hits=2, confirm_window=3)
    >>> tracks = None
    >>> for scan in range(3):   # one target moving at 1 m/s along x, seen every 0.1 s
    ...     z = torch.tensor([[0.1 * scan, 0.0, 1.0, 0.0]])
    ...     tracks = tracker.step(tracks, 0.1 * scan, z, 0.01 * torch.eye(4).expand(1, 4, 4))
    >>> tracks.ids.tolist(), tracks.confirmed.tolist()
    ([0], [True])
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, replace

import torch
from torch import Tensor

from estimators import IMM, KalmanFilter, keys
from tracking.association import gnn
from tracking.gating import check_detections, chi_square_quantile, gate, predict_tracks
from tracking.probabilistic import probabilistic_update
from tracking.updates import recurrent_state, start_tracks, update_tracks, with_measurement

ASSOCIATIONS = ("most_pairs", "least_distance", "pda", "jpda")
PROBABILISTIC = ("pda", "jpda")


@dataclass
class Tracks:
    """The tracks between scans: the filter's recurrent ``state`` (each entry ``[N, ...]``),
    ``ids [N]``, ``hits [N]`` (a bit per scan of the confirmation window, newest lowest),
    ``updates [N]`` (hits since birth, the start included), ``misses [N]`` (consecutive),
    ``age [N]`` (scans since birth), ``confirmed [N]``, the last scan's ``time``, the
    ``next_id`` and, with an ``out_of_sequence_lag``, the ``history`` of recent scans that a
    late scan is replayed with."""

    state: dict
    ids: Tensor
    hits: Tensor
    updates: Tensor
    misses: Tensor
    age: Tensor
    confirmed: Tensor
    time: float | None
    next_id: int
    history: tuple = ()  # the scans within the tracker's out_of_sequence_lag, oldest first (_Scan)

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def position(self) -> Tensor:
        """``[N, 2]``: each track's estimated position."""
        return self.state[keys.POSTERIOR_STATE][:, :2]

    def select(self, keep: Tensor) -> Tracks:
        """The tracks where ``keep [N]`` (bool or indices)."""
        return replace(self, state={k: v[keep] for k, v in self.state.items()}, ids=self.ids[keep], hits=self.hits[keep], updates=self.updates[keep],
                       misses=self.misses[keep], age=self.age[keep], confirmed=self.confirmed[keep])


@dataclass(frozen=True)
class _Scan:
    """A scan as :meth:`Tracker.step` took it, and the tracks before it (without their history)."""

    time: float
    z: Tensor
    R: Tensor
    context: dict
    sensor: str | None
    before: Tracks | None


class Tracker:
    """A multi-target tracker on ``estimator`` (module docstring).

    Args:
        estimator: a :class:`~estimators.KalmanFilter` (or its unscented form) or an
            :class:`~estimators.IMM`, with the measurement model of the detections.
        gate_probability: the chi-square gate's probability.
        confirm_hits, confirm_window: M and N of the M-of-N confirmation (``confirm_window``
            None: confirmed at the M-th hit, whenever it comes).
        max_misses: consecutive misses after which a confirmed track is deleted.
        tentative_misses: with ``confirm_window=None``, the consecutive misses after which a
            tentative track is deleted.
        confirmed_first: confirmed tracks take their detections before tentative ones.
        association: ``"most_pairs"`` or ``"least_distance"`` (a GNN, module docstring), or
            ``"pda"`` / ``"jpda"`` (:mod:`tracking.probabilistic`: every gated detection
            weighs in; a track is hit where its gate holds one, only detections outside
            every gate start tracks, and of two tracks on one object the lesser goes).
        detection_probability, clutter_density: ``P_D`` and ``λ`` (per unit of measurement
            space) of PDA and JPDA.
        pre_gate, margin: as :func:`~tracking.gating.gate`'s.
        sensors: for several sensors, each one's measurement model by name; a scan then names
            its sensor (:meth:`step`'s ``sensor``), and every track takes its detections in
            the model of the scan's sensor, one state for all (scans in time order).
        out_of_sequence_lag: None (the default): a scan older than the last one is an error.
            A number of seconds: the tracks keep the scans of that many seconds before the
            newest (:attr:`Tracks.history`), and a scan up to that much older than the newest
            is processed in its place in time, by replaying the tracks from just before it
            through it and every later scan (exactly the tracks in-order scans give; the ids
            of tracks born after the late scan may change, and the replay costs a step per
            later scan; a late scan with the time of a kept one is taken after it, as scans of
            one time are in order of arrival). An older scan is an error naming the lag.
    """

    def __init__(self, estimator, gate_probability: float = 0.99, confirm_hits: int = 3, confirm_window: int | None = 5,
                 max_misses: int = 3, tentative_misses: int = 2, confirmed_first: bool = False,
                 association: str = "most_pairs", detection_probability: float | None = None,
                 clutter_density: float | None = None, pre_gate: bool = True, margin: float = 0.0,
                 sensors: dict | None = None, out_of_sequence_lag: float | None = None) -> None:
        if not isinstance(estimator, (KalmanFilter, IMM)):
            raise TypeError(f"Tracker: {type(estimator).__name__} has no Gaussian prior to gate with; expected a "
                            "KalmanFilter, an UnscentedKalmanFilter or an IMM")
        for name, value in (("confirm_hits", confirm_hits), ("confirm_window", confirm_window or 1),
                            ("max_misses", max_misses), ("tentative_misses", tentative_misses)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"Tracker: {name} must be an integer >= 1, got {value!r}")
        if confirm_window is not None and not confirm_hits <= confirm_window <= 62:
            raise ValueError(f"Tracker: expected confirm_hits <= confirm_window <= 62, got {confirm_hits}, {confirm_window}")
        if association not in ASSOCIATIONS:
            raise ValueError(f"Tracker: association must be one of {ASSOCIATIONS}, got {association!r}")
        if association in PROBABILISTIC and (detection_probability is None or clutter_density is None):
            raise ValueError(f"Tracker: association {association!r} needs detection_probability and clutter_density")
        if association in PROBABILISTIC and confirmed_first:
            raise ValueError(f"Tracker: association {association!r} weighs every track's hypotheses jointly; "
                             "confirmed_first is for the GNN")
        self.detection_probability, self.clutter_density = detection_probability, clutter_density
        self.estimator, self.gate_probability = estimator, float(gate_probability)
        self.confirm_hits, self.confirm_window, self.max_misses = confirm_hits, confirm_window, max_misses
        self.tentative_misses, self.confirmed_first, self.association = tentative_misses, bool(confirmed_first), association
        self.pre_gate, self.margin = pre_gate, float(margin)
        self.sensors = {name: with_measurement(estimator, model) for name, model in (sensors or {}).items()}
        if out_of_sequence_lag is not None and (isinstance(out_of_sequence_lag, bool)
                                                or not isinstance(out_of_sequence_lag, (int, float))
                                                or not 0 <= out_of_sequence_lag < float("inf")):
            raise ValueError(f"Tracker: out_of_sequence_lag must be None or a finite number of seconds >= 0, "
                             f"got {out_of_sequence_lag!r}")
        self.out_of_sequence_lag = out_of_sequence_lag

    def _associate(self, prediction: dict, tracks: Tensor, z: Tensor, R: Tensor, context: dict,
                   detections: Tensor) -> Tensor:
        """GNN of the tracks ``tracks`` (indices) over the detections ``detections`` (indices):
        the detection (an index into ``z``) each takes, or -1."""
        if len(tracks) == 0 or len(detections) == 0:
            return torch.full((len(tracks),), -1, dtype=torch.long, device=z.device)
        pairs = gate(self.estimator, {k: v[tracks] for k, v in prediction.items()}, z[detections], R[detections],
                     {k: v[detections] for k, v in context.items()}, self.gate_probability, self.pre_gate, self.margin)
        if self.association == "least_distance":
            chosen = gnn(pairs, len(tracks), len(detections), cost=pairs.distance.sqrt(), miss_cost=pairs.threshold**0.5)
        else:
            chosen = gnn(pairs, len(tracks), len(detections))
        return torch.where(chosen >= 0, detections[chosen.clamp_min(0)], -1)

    def _assignment(self, tracks: Tracks, prediction: dict, z: Tensor, R: Tensor, context: dict) -> Tensor:
        """The GNN's detection for each track (-1: none): one assignment over every track, or
        the confirmed tracks first and the tentative ones on the detections they left."""
        everything = torch.arange(len(z), device=z.device)
        if not self.confirmed_first:
            return self._associate(prediction, torch.arange(len(tracks), device=z.device), z, R, context, everything)
        assignment = torch.full((len(tracks),), -1, dtype=torch.long, device=z.device)
        first = torch.nonzero(tracks.confirmed).flatten()
        assignment[first] = self._associate(prediction, first, z, R, context, everything)
        left = torch.ones(len(z), dtype=torch.bool, device=z.device)
        left[assignment[assignment >= 0]] = False
        second = torch.nonzero(~tracks.confirmed).flatten()
        assignment[second] = self._associate(prediction, second, z, R, context, everything[left])
        return assignment

    def _duplicates(self, state: dict, pairs, updates: Tensor, ids: Tensor) -> Tensor:
        """``[N]`` bool: tracks that follow the same object as another. PDA and JPDA update
        every track with every detection in its gate, so two tracks on one object never part
        (coalescence); of two tracks whose gates share a detection and whose estimates (position
        and velocity) are closer than the gate (``Δᵀ (P₁ + P₂)⁻¹ Δ``), the one with fewer
        updates (then the younger) goes."""
        n = len(ids)
        if len(pairs.track) < 2:
            return torch.zeros(n, dtype=torch.bool, device=ids.device)
        order = torch.argsort(pairs.detection, stable=True)
        track, detection = pairs.track[order], pairs.detection[order]
        same = detection[1:] == detection[:-1]  # consecutive pairs sharing a detection
        first, second = track[:-1][same], track[1:][same]
        if len(first) == 0:
            return torch.zeros(n, dtype=torch.bool, device=ids.device)
        x, P = state[keys.POSTERIOR_STATE][..., :4], state[keys.POSTERIOR_COVARIANCE][..., :4, :4]
        difference = x[first] - x[second]
        distance = (difference[:, None, :] @ torch.linalg.solve(P[first] + P[second], difference[:, :, None]))[:, 0, 0]
        close = distance <= chi_square_quantile(self.gate_probability, 4)
        # The loser of each close couple: fewer updates, then the larger id (the younger).
        second_loses = (updates[second] < updates[first]) | ((updates[second] == updates[first]) & (ids[second] > ids[first]))
        loser = torch.where(second_loses, second, first)[close]
        duplicate = torch.zeros(n, dtype=torch.bool, device=ids.device)
        duplicate[loser] = True
        return duplicate

    def empty(self, z: Tensor) -> Tracks:
        """No tracks, in the dtype and on the device of ``z``."""
        started = start_tracks(self.estimator, z[:0], torch.zeros(0, z.shape[-1], z.shape[-1], dtype=z.dtype, device=z.device),
                               {k: z.new_zeros(0, d) for k, d in zip(self.estimator.measurement.context_keys,
                                                                     self.estimator.measurement.context_dims)})
        long = torch.zeros(0, dtype=torch.long, device=z.device)
        return Tracks(started, long, long, long, long, long, long.bool(), None, 0)

    def _hit_count(self, hits: Tensor) -> Tensor:
        return sum((hits >> bit) & 1 for bit in range(self.confirm_window))

    def step(self, tracks: Tracks | None, time: float, z: Tensor, R: Tensor, context: dict | None = None,
             sensor: str | None = None) -> Tracks:
        """One scan at ``time`` (s) with detections ``z [M, n]``, ``R [M, n, n]`` (and the
        measurement model's ``context`` entries ``[M, k]``), from ``sensor`` where the tracker
        has several: the tracks after it."""
        time, context = float(time), dict(context or {})
        if self.sensors or sensor is not None:
            if sensor not in self.sensors:
                raise ValueError(f"Tracker.step: sensor {sensor!r} is not one of the tracker's sensors "
                                 f"{sorted(self.sensors)}")
            scan = replace_estimator(self, self.sensors[sensor])
        else:
            scan = self
        check_detections(scan.estimator.measurement, z, R, context)
        if tracks is not None and tracks.time is not None and time < tracks.time:
            return self._out_of_sequence(tracks, _Scan(time, z, R, context, sensor, None))
        after = scan._in_order(tracks, time, z, R, context)
        if self.out_of_sequence_lag is None:
            return after
        recent = tuple(s for s in (tracks.history if tracks is not None else ()) if s.time >= time - self.out_of_sequence_lag)
        before = replace(tracks, history=()) if tracks is not None else None
        # Copies: a caller that refills one buffer every scan must not rewrite the replay.
        kept = _Scan(time, z.clone(), R.clone(), {k: v.clone() for k, v in context.items()}, sensor, before)
        return replace(after, history=(*recent, kept))

    def _out_of_sequence(self, tracks: Tracks, late: _Scan) -> Tracks:
        """The tracks as if ``late`` had come in its place in time: replayed from the tracks
        before the first later scan, through ``late`` and every later scan."""
        lag = self.out_of_sequence_lag
        if lag is None:
            raise ValueError(f"Tracker.step: the scan's time {late.time} s is before the last scan's {tracks.time} s; "
                             "scans must come in time order, or set Tracker(out_of_sequence_lag=seconds) to "
                             "process a late scan in its place")
        if late.time < tracks.time - lag:
            raise ValueError(f"Tracker.step: the scan's time {late.time} s is {tracks.time - late.time:g} s before the "
                             f"last scan's {tracks.time} s, more than the out_of_sequence_lag of {lag:g} s")
        earlier = tuple(s for s in tracks.history if s.time <= late.time)
        later = [s for s in tracks.history if s.time > late.time]  # the newest scan at least
        if not later:
            raise ValueError("Tracker.step: a late scan, but these tracks carry no history of recent scans (they come "
                             "from a tracker without out_of_sequence_lag)")
        base = later[0].before
        replayed = replace(base, history=earlier) if base is not None else None
        for scan in (late, *later):
            replayed = self.step(replayed, scan.time, scan.z, scan.R, scan.context, scan.sensor)
        return replayed

    def _in_order(self, tracks: Tracks | None, time: float, z: Tensor, R: Tensor, context: dict) -> Tracks:
        """One scan no earlier than the last, with this tracker's filter (:meth:`step`)."""
        tracks = self.empty(z) if tracks is None else tracks
        probabilistic = self.association in PROBABILISTIC
        hit = torch.zeros(len(tracks), dtype=torch.bool, device=z.device)  # took a detection (or gated one: PDA, JPDA)
        taken = torch.zeros(len(z), dtype=torch.bool, device=z.device)  # no track is born of it
        state, pairs = tracks.state, None
        if len(tracks):
            dt = torch.tensor(time - tracks.time, dtype=z.dtype, device=z.device)
            prediction = predict_tracks(self.estimator, tracks.state, dt)
            if probabilistic:
                pairs = gate(self.estimator, prediction, z, R, context, self.gate_probability, self.pre_gate, self.margin)
                state = recurrent_state(probabilistic_update(self.estimator, prediction, z, R, context, pairs,
                                                             self.detection_probability, self.clutter_density,
                                                             joint=self.association == "jpda"))
                hit[pairs.track], taken[pairs.detection] = True, True
            else:
                assignment = self._assignment(tracks, prediction, z, R, context)
                state = recurrent_state(update_tracks(self.estimator, prediction, z, R, context, assignment))
                hit = assignment >= 0
                taken[assignment[hit]] = True
        window = (1 << (self.confirm_window or 62)) - 1
        hits, updates = ((tracks.hits << 1) | hit.long()) & window, tracks.updates + hit.long()
        age, misses = tracks.age + 1, torch.where(hit, 0, tracks.misses + 1)
        if self.confirm_window is None:
            confirmed = tracks.confirmed | (updates >= self.confirm_hits)
            tentative_lives = misses < self.tentative_misses
        else:
            count = self._hit_count(hits)
            confirmed = tracks.confirmed | (count >= self.confirm_hits)
            tentative_lives = count + (self.confirm_window - age).clamp_min(0) >= self.confirm_hits
        # A track confirmed at this scan was hit at it: only the earlier confirmed can be deleted.
        keep = torch.where(confirmed, misses < self.max_misses, tentative_lives)
        if pairs is not None:
            keep &= ~self._duplicates(state, pairs, updates, tracks.ids)
        survivors = replace(tracks, state=state, hits=hits, updates=updates, misses=misses, age=age,
                            confirmed=confirmed).select(keep)
        births = torch.nonzero(~taken).flatten()
        born = start_tracks(self.estimator, z[births], R[births], {k: v[births] for k, v in context.items()})
        n_born = len(births)
        ones = torch.ones(n_born, dtype=torch.long, device=z.device)
        return Tracks(
            state={k: torch.cat([survivors.state[k], born[k]]) for k in survivors.state},
            ids=torch.cat([survivors.ids, tracks.next_id + torch.arange(n_born, device=z.device)]),
            hits=torch.cat([survivors.hits, ones]), updates=torch.cat([survivors.updates, ones]),
            misses=torch.cat([survivors.misses, 0 * ones]),
            age=torch.cat([survivors.age, ones]),
            confirmed=torch.cat([survivors.confirmed, torch.full((n_born,), self.confirm_hits <= 1, device=z.device)]),
            time=time, next_id=tracks.next_id + n_born)


def replace_estimator(tracker: Tracker, estimator) -> Tracker:
    """``tracker``'s settings with another view of its filter, and no sensors of its own."""
    scan = copy.copy(tracker)
    scan.estimator, scan.sensors = estimator, {}
    return scan
