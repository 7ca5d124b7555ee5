"""The click's perception in simulation: services loaded once per cell or headless run and injected into its trials
(sim.trial.TrialRunner), and the simulator's own segmenter and prior registered beside the pipeline's.

:class:`Perception` holds the click's settings, the flow network loaded once (pipeline.perception.flow) and the click
segmenter by name; :meth:`Perception.accept` is a click's segmentation, grasp point and prior.

Registered in the same tables as the pipeline's, so that a name is all a config or a bench gives:

- the ``"ground_truth"`` segmenter (pipeline.perception.segment.SEGMENTERS): the simulator's own mask of the part
  under the click (sim.segmentation.GroundTruthSegmenter), for ablations;
- the ``"adversarial"`` prior (pipeline.perception.prior.PRIORS): the part's true twist made wrong on purpose
  (sim.adversarial), for the benches' test that force and kinematics correct vision.

Both are built on the simulator's ground truth (:class:`GroundTruth`), which a trial hands them; on a robot there is
none, and they refuse with a message saying so.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from pipeline.perception.click import ClickConfig, ClickedPart, interpret_click
from pipeline.perception.prior import (
    AffordancePrior,
    PartView,
    PriorOptions,
    heuristic_part_prior,
    register_prior,
)
from pipeline.perception.segment import (
    LEARNED_SEGMENTERS,
    check_segmenter_name,
    make_segmenter,
    register_segmenter,
)
from pipeline.robot_interface import RGBDFrame
from sim.adversarial import ADVERSARIAL, adversarial_prior, wrong_for
from sim.segmentation import GroundTruthSegmenter
from sim.world import World

log = logging.getLogger("ajar.perception")

GROUND_TRUTH = "ground_truth"
"""The simulator's own segmenter's name."""


@dataclass(frozen=True)
class GroundTruth:
    """What the simulator knows of a click's scene, for the segmenter and prior built on it."""

    world: World
    frame: RGBDFrame
    """The camera frame the click was made in (its segmentation ids)."""
    part_index: int | None
    """The part the trial is about (the emulated click's), or None: the part under the grasp point."""
    seed: int
    """The trial's seed (the adversarial prior's variant)."""


def _ground_truth_segmenter(config=None, exclude=None, checkpoint=None, truth: GroundTruth | None = None):
    if truth is None:
        raise ValueError("the ground_truth segmenter is the simulator's own mask: it needs the simulator's truth")
    return GroundTruthSegmenter(truth.frame, truth.world.built.part_segmentation_ids)


def _adversarial_part_prior(view: PartView, rng: np.random.Generator, options: PriorOptions) -> AffordancePrior:
    """The heuristic prior's points (the same subsample, the same random draws), the flow of the truth made wrong."""
    truth = options.truth
    if not isinstance(truth, GroundTruth):
        raise ValueError("the adversarial prior is the simulator's truth made wrong: it needs that truth")
    points = heuristic_part_prior(view, rng, options).points_world
    index = truth.part_index if truth.part_index is not None else truth.world.part_at(view.grasp_world)
    if index is None:
        raise ValueError("the adversarial prior needs the part the click is on; the grasp point is on none")
    part = truth.world.model.parts[index]
    wrong = wrong_for(part, truth.seed)
    return adversarial_prior(part, truth.world.config.T_world_object, points, view.grasp_world, wrong,
                             options.network_min_std)  # fmt: skip


register_segmenter(GROUND_TRUTH, _ground_truth_segmenter)
register_prior(ADVERSARIAL, _adversarial_part_prior)


class Perception:
    """The click's perception services, loaded once: ``click`` (the prior by name, its weights, the points) and the
    click segmenter ``segmenter`` by name (default: ``click.segmenter``). The flow network is loaded when first
    needed and kept (:meth:`warm_up` loads it, and runs each network once, before the first click)."""

    def __init__(self, click: ClickConfig | None = None, segmenter: str | None = None) -> None:
        self.click = click if click is not None else ClickConfig()
        self.segmenter = segmenter if segmenter is not None else self.click.segmenter
        check_segmenter_name(self.segmenter, "the click segmenter")
        self._predictor = None

    @property
    def predictor(self):
        """The flow network (pipeline.perception.flow.FlowPredictor) for the "network" prior, loaded once; None for
        the other priors."""
        if self._predictor is None and self.click.prior == "network":
            from pipeline.perception.flow import WEIGHTS, cached_predictor

            self._predictor = cached_predictor(WEIGHTS if self.click.weights is None else self.click.weights)
        return self._predictor

    def accept(self, frame: RGBDFrame, click_uv: tuple[float, float], rng: np.random.Generator,
               exclude: np.ndarray, truth: GroundTruth | None = None) -> ClickedPart:  # fmt: skip
        """The click at ``click_uv`` [px] in ``frame``: mask, grasp point and prior (pipeline.perception.click;
        SegmentationError with the reason when it selects no part). ``exclude`` (H, W) bool: the robot's pixels."""
        segmenter = make_segmenter(self.segmenter, config=self.click.segment, exclude=exclude, truth=truth)
        return interpret_click(frame, click_uv, rng, self.click, exclude, predictor=self.predictor, segmenter=segmenter,
                               truth=truth)  # fmt: skip

    def warm_up(self) -> None:
        """Load the networks these settings use and run each once (torch builds its kernels on the first call: ~1.5 s
        the operator's first click would otherwise wait for). A bad weights file is only logged: the click refuses
        with its reason."""
        try:
            if self.predictor is not None:
                points = np.random.default_rng(0).uniform(-0.3, 0.3, (1200, 3))
                self.predictor.predict(points, points[:, 0] > 0.1)
            if self.segmenter in LEARNED_SEGMENTERS:
                from pipeline.perception.segment_net import NetworkSegmenter

                rgb, depth, K = np.zeros((480, 640, 3), np.uint8), np.full((480, 640), 1.0), np.diag([615.0, 615, 1])
                NetworkSegmenter().logits(rgb, depth, K, (320, 240))
        except Exception:  # noqa: BLE001 -- a bad weights file is refused, with its reason, at the click
            log.exception("warming up the perception services failed")
