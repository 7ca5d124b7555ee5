"""The estimator journal: an :class:`ArticulationEstimator` that keeps its every input and solve -- to rebuild it
without chosen measurements (:meth:`EstimatorJournal.rollback`: the measurements after a slip are not the part's)
and to write them to an episode as they happen (pipeline.recording.episode replays them to the same estimates)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from pipeline.estimation.estimator import ArticulationEstimate, ArticulationEstimator, EstimatorConfig

Sink = Callable[..., None]
"""``sink(event, **fields)``: where the journal sends its inputs and solves (an episode's writer)."""


class EstimatorJournal:
    """An :class:`ArticulationEstimator` whose every input and solve is kept (and sent to ``sink``), so that it can
    be rebuilt without chosen measurements (:meth:`rollback`) and an episode replayed exactly. Same calls as the
    estimator; ``stream`` names it in the episode."""

    def __init__(
        self, T_world_base: np.ndarray, config: EstimatorConfig | None = None, sink: Sink | None = None,
        stream: str = "trial",
    ) -> None:  # fmt: skip
        self.config = config if config is not None else EstimatorConfig()
        self.T_world_base = np.array(T_world_base, dtype=np.float64)
        self.stream, self._sink = stream, sink
        self._inputs: list[tuple[str, dict]] = []
        self.estimator = ArticulationEstimator(self.T_world_base, config=self.config)
        self._emit("estimator", T_world_base=self.T_world_base, config=self.config)

    @property
    def num_kinematic(self) -> int:
        return self.estimator.num_kinematic

    def add(self, kind: str, fields: dict) -> None:
        """An input by its event name and fields ("affordance", "force", "kinematic"), as an episode records it."""
        _apply(self, kind, fields)

    def add_affordance(self, points_world, flow_world, flow_std_world, rival_flows_world=None) -> None:
        fields = {"points": np.asarray(points_world, float), "flow": np.asarray(flow_world, float),
                  "std": np.asarray(flow_std_world, float)}  # fmt: skip
        if rival_flows_world is not None and len(rival_flows_world):
            fields["rivals"] = np.asarray(rival_flows_world, float)
        _apply(self.estimator, "affordance", fields)
        self._keep("affordance", fields)

    def add_force(self, force_world, contact_point_world=None, one_sided: bool = False) -> None:
        if contact_point_world is None:
            raise ValueError("EstimatorJournal.add_force needs the contact point (it is recorded)")
        fields = {"force": np.asarray(force_world, float), "contact": np.asarray(contact_point_world, float),
                  "one_sided": bool(one_sided)}  # fmt: skip
        self.estimator.add_force(fields["force"], fields["contact"], fields["one_sided"])
        self._keep("force", fields)

    def add_kinematic(self, T_world_ee) -> None:
        fields = {"T_world_ee": np.asarray(T_world_ee, float)}
        self.estimator.add_kinematic(fields["T_world_ee"])
        self._keep("kinematic", fields)

    def solve(self, t: float | None = None) -> ArticulationEstimate:
        estimate = self.estimator.solve()
        self._inputs.append(("solve", {}))
        self._emit(
            "solve",
            t=t,
            twist=estimate.twist,
            covariance=estimate.twist_covariance,
            band_covariance=estimate.band_covariance,
            joint_type=estimate.joint_type,
            theta=float(estimate.theta[-1]) if len(estimate.theta) else 0.0,
        )
        return estimate

    def rollback(self, keep_kinematic: int, t: float | None = None) -> None:
        """Take the estimator back to where it was before its kinematic measurements after the first
        ``keep_kinematic``: its inputs and solves up to then are run again in order (the estimator is
        deterministic, so it is the very estimator it was then, incremental history and all -- a fresh batch solve
        could, say, settle a slide's sign the other way), and the vision and force factors that came later are
        added on. Call solve() after."""
        if not 0 <= keep_kinematic <= self.num_kinematic:
            raise ValueError(f"keep_kinematic must be in 0..{self.num_kinematic}, got {keep_kinematic}")
        self._emit("rollback", t=t, keep_kinematic=keep_kinematic)
        kept, seen = [], 0
        self.estimator = ArticulationEstimator(self.T_world_base, config=self.config)
        for kind, fields in self._inputs:
            if kind == "kinematic":
                seen += 1
            if seen > keep_kinematic and kind in ("kinematic", "solve"):
                continue  # after the kept measurements: only the vision and force factors are taken on
            kept.append((kind, fields))
            if kind == "solve":
                self.estimator.solve()
            else:
                _apply(self.estimator, kind, fields)
        self._inputs = kept

    def _keep(self, kind: str, fields: dict) -> None:
        self._inputs.append((kind, fields))
        self._emit(kind, **fields)

    def _emit(self, kind: str, **fields) -> None:
        if self._sink is not None:
            self._sink(kind, stream=self.stream, **fields)


def _apply(estimator: ArticulationEstimator | EstimatorJournal, kind: str, fields: dict) -> None:
    """Give ``estimator`` one recorded input (an episode event's name and fields)."""
    if kind == "affordance":
        rivals = fields.get("rivals")  # episodes from before the flow modes have none
        rivals = None if rivals is None or np.size(rivals) == 0 else np.asarray(rivals, float)
        estimator.add_affordance(fields["points"], fields["flow"], fields["std"], rivals)
    elif kind == "force":
        estimator.add_force(fields["force"], fields["contact"], fields["one_sided"])
    elif kind == "kinematic":
        estimator.add_kinematic(fields["T_world_ee"])
    else:
        raise ValueError(f"not an estimator input: {kind!r}")
