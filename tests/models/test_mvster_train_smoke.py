import importlib.util
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "bench" / "train_smoke.py"


@pytest.mark.slow
def test_briefly_trained_model_beats_random_init():
    spec = importlib.util.spec_from_file_location("train_smoke", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    res = mod.run(steps=60, size=(64, 128), views=3)
    assert res["after"]["abs_rel"] < 0.8 * res["before"]["abs_rel"], res
    assert res["after"]["within_5pct"] > res["before"]["within_5pct"], res
