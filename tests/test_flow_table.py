"""bench.flow_table's bookkeeping: the flow-quality figures (hedged vs confidently wrong) and the outside parts a
--quick run picks (no simulation: fast)."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from bench import flow_table


def _flows(n: int = 50) -> tuple[np.ndarray, np.ndarray]:
    on_part = np.r_[np.ones(n, dtype=bool), np.zeros(10, dtype=bool)]
    true_flow = np.zeros((n + 10, 3))
    true_flow[:n, 0] = 0.05  # a drawer pulled out along x: 50 mm per point
    return on_part, true_flow


def test_a_perfect_prediction_has_cosine_one_and_no_error():
    on_part, true_flow = _flows()
    q = flow_table._flow_quality(on_part, true_flow.copy(), np.full_like(true_flow, 0.005), true_flow)
    assert q["cosine"] == pytest.approx(1.0)
    assert q["error_mm"] == pytest.approx(0.0)
    assert q["flow_mm"] == pytest.approx(50.0)
    assert q["std_mm"] == pytest.approx(5.0 * np.sqrt(3))


def test_confidently_wrong_shows_as_error_far_above_std_and_hedging_does_not():
    on_part, true_flow = _flows()
    wrong = -true_flow  # pushed in instead of pulled out
    confident = flow_table._flow_quality(on_part, wrong, np.full_like(true_flow, 0.002), true_flow)
    hedged = flow_table._flow_quality(on_part, wrong, np.full_like(true_flow, 0.1), true_flow)
    assert confident["cosine"] == pytest.approx(-1.0)
    assert confident["error_mm"] == pytest.approx(100.0)
    assert confident["error_over_std"] > 10, "a 100 mm error under a 3.5 mm std is confidently wrong"
    assert hedged["error_over_std"] < 1
    assert hedged["nll"] < confident["nll"], "the likelihood rewards hedging when the direction is wrong"


def test_a_quick_external_run_takes_the_first_part_of_each_kind_with_the_full_sets_seeds(monkeypatch):
    def obj(name: str, source: str, joints: list[str]):
        return SimpleNamespace(name=name, source=source, parts=[SimpleNamespace(joint=j) for j in joints])

    outside = [
        obj("ssynth_base_cabinet_00", "scene-synthesizer", ["drawer", "door"]),
        obj("ssynth_base_cabinet_01", "scene-synthesizer", ["door"]),
        obj("ssynth_microwave_00", "scene-synthesizer", ["door"]),
        obj("kitchen_hinge_cabinet", "gymnasium-robotics kitchen", ["left", "right"]),
        obj("metaworld_window", "metaworld", ["slide"]),
        obj("metaworld_window_horizontal", "metaworld", ["slide"]),
    ]
    monkeypatch.setattr(flow_table, "_outside_objects", lambda _dir: outside)
    full = flow_table._external_jobs(flow_table.Args(source="external", objects_dir=Path("x")))
    assert [k for k, _, _ in full] == list(range(8))
    quick = flow_table._external_jobs(flow_table.Args(source="external", objects_dir=Path("x"), quick=True))
    picked = [(k, o.name, p.joint) for k, o, p in quick]
    assert picked == [
        (0, "ssynth_base_cabinet_00", "drawer"),
        (3, "ssynth_microwave_00", "door"),
        (4, "kitchen_hinge_cabinet", "left"),
        (6, "metaworld_window", "slide"),
        (7, "metaworld_window_horizontal", "slide"),
    ]


def test_the_summary_rates_count_each_method_and_mode():
    rows = [
        {"method": m, "mode": mode, "success": ok, "net_ms": 10.0, "solve_ms": 5.0 if m != "maxflow" else 0.0}
        for m, mode, ok in [
            ("maxflow", "single", False),
            ("maxflow", "single", True),
            ("factor1000", "single", True),
            ("factor1000", "single", True),
            ("factor1000", "multi", False),
        ]
    ]
    s = flow_table._summary_rates(rows)
    assert s["single_maxflow"] == 0.5 and s["single_factor1000"] == 1.0
    assert s["single_gain_vs_maxflow"] == 0.5
    assert s["multi_factor1000"] == 0.0 and np.isnan(s["multi_maxflow"])
    assert s["infer_ms_factor1000"] == 15.0 and s["infer_ms_maxflow"] == 10.0


def test_a_quick_call_for_outside_objects_reuses_a_full_set_instead_of_wiping_it(monkeypatch, tmp_path):
    from sim import external_objects as ext

    def obj(name: str):
        return SimpleNamespace(name=name)

    full = [obj("ssynth_base_cabinet_00"), obj("ssynth_base_cabinet_01"), obj("ssynth_microwave_00"),
            obj("kitchen_microwave"), obj("metaworld_drawer")]  # fmt: skip
    monkeypatch.setattr(ext, "_read_manifest", lambda _dir, key: None if key["quick"] else full)
    monkeypatch.setattr(ext.shutil, "rmtree", lambda *a, **k: pytest.fail("a quick call wiped the full set"))
    quick = ext.external_objects(tmp_path, quick=True)
    assert [o.name for o in quick] == ["ssynth_base_cabinet_00", "ssynth_microwave_00", "kitchen_microwave",
                                       "metaworld_drawer"]  # fmt: skip
