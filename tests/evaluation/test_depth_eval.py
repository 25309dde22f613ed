import numpy as np
import torch

from mvs_pipeline.cli import main
from mvs_pipeline.evaluation.depth import DepthMetrics, evaluate_dirs


def test_metrics_known_values():
    gt = torch.full((1, 2, 4), 100.0)
    pred = gt.clone()
    pred[0, 0, 0] += 0.5  # below every threshold
    pred[0, 0, 1] += 2.0  # > 1 unit, > 1 %
    pred[0, 0, 2] += 5.0  # > 3 units, > 3 %
    pred[0, 1, 3] = 0.0  # invalid GT below: ignored
    mask = torch.ones_like(gt, dtype=torch.bool)
    mask[0, 1, 3] = False
    m = DepthMetrics()
    m.add("final", pred, gt, mask)
    r = m.result()["final"]
    assert r["pixels"] == 7
    assert np.isclose(r["epe"], 7.5 / 7)
    assert np.isclose(r["e1"], 200 / 7) and np.isclose(r["e3"], 100 / 7)
    assert np.isclose(r["rel1"], 200 / 7) and np.isclose(r["rel3"], 100 / 7)


def test_per_stage_metrics_use_downsampled_gt():
    gt = torch.full((1, 8, 8), 50.0)
    stages = [{"depth": torch.full((1, 2, 2), 50.0)}, {"depth": torch.full((1, 4, 4), 60.0)}]
    out = {"depth": gt + 1.5, "stages": stages}
    m = DepthMetrics()
    m.add_output(out, gt, gt > 0)
    r = m.result()
    assert r["stage1"]["epe"] == 0 and r["stage1"]["pixels"] == 4
    assert np.isclose(r["stage2"]["epe"], 10.0) and r["stage2"]["pixels"] == 16
    assert np.isclose(r["final"]["e1"], 100.0) and r["final"]["e3"] == 0


def test_eval_depth_command(tmp_path, capsys):
    (tmp_path / "pred").mkdir()
    (tmp_path / "gt").mkdir()
    gt = np.full((4, 4), 200.0, np.float32)
    gt[0] = 0
    np.save(tmp_path / "gt" / "a.npy", gt)
    np.save(tmp_path / "pred" / "a.npy", np.full((2, 2), 204.0, np.float32))  # lower resolution: resized
    res = evaluate_dirs(tmp_path / "pred", tmp_path / "gt")
    assert np.isclose(res["final"]["epe"], 4.0) and res["final"]["pixels"] == 12
    assert main(["eval", "depth", str(tmp_path / "pred"), str(tmp_path / "gt")]) == 0
    assert "EPE" in capsys.readouterr().out
    assert main(["eval", "depth", str(tmp_path / "pred"), str(tmp_path / "nothere")]) != 0
