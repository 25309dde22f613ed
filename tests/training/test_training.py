import csv

import pytest
import torch

from mvs_pipeline.data.augment import AugmentConfig
from mvs_pipeline.data.datasets import DataConfig
from mvs_pipeline.data.synthetic import SynthConfig, generate
from mvs_pipeline.errors import ConfigError, InputError
from mvs_pipeline.models import load_checkpoint
from mvs_pipeline.training import Trainer, export_weights, load_train_config
from mvs_pipeline.training.config import ModelConfig, OptimConfig, TrainConfig, TrainLoopConfig
from mvs_pipeline.training.schedule import learning_rate


@pytest.fixture(scope="module")
def tiny_sets(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    cfg = SynthConfig(height=64, width=64, views=3, supersample=1, layout="orbit")
    generate(root / "train", 2, 1, cfg)
    generate(root / "val", 1, 99, cfg)
    return root


def _cfg(root, out, steps=4, model=None, **train):
    data = DataConfig(root=str(root / "train"), num_views=2, crop=[64, 64], augment=AugmentConfig(jpeg_prob=0.0))
    val = DataConfig(root=str(root / "val"), num_views=2, crop=[64, 64])
    return TrainConfig(data=data, val=val, model=model or ModelConfig(), optim=OptimConfig(lr=1e-3, warmup_steps=2),
                       train=TrainLoopConfig(steps=steps, batch_size=1, out_dir=str(out), checkpoint_every=2,
                                             log_every=1, val_every=0, val_samples=2, threads=2, **train))


def test_repeated_steps_on_one_batch_decrease_the_loss(tiny_sets, tmp_path):
    cfg = _cfg(tiny_sets, tmp_path / "run", steps=100)
    cfg.optim.warmup_steps = 0
    trainer = Trainer(cfg, torch.device("cpu"))
    batch, _ = trainer.batch_at(0)
    losses = []
    for _ in range(6):
        losses.append(trainer.train_step(batch)["loss"])
        trainer.step += 1
    # how fast depends on the sample: 5-13 % over 6 steps on the photo-like synthetic scenes
    assert losses[-1] < 0.97 * losses[0] and losses[-1] == min(losses), losses


def test_resume_reproduces_the_same_state(tiny_sets, tmp_path):
    # guided ranges draw from the torch RNG every step, so the RNG state must resume too
    guided = ModelConfig(guided_ranges=0.5)
    straight = Trainer(_cfg(tiny_sets, tmp_path / "a", model=guided), torch.device("cpu"))
    straight.run()
    first = Trainer(_cfg(tiny_sets, tmp_path / "b", model=guided), torch.device("cpu"))
    first.run(stop_at=2)  # as if interrupted after the step-2 checkpoint
    resumed = Trainer(_cfg(tiny_sets, tmp_path / "b", model=guided), torch.device("cpu"))
    with pytest.raises(ConfigError, match="config changed"):
        Trainer(_cfg(tiny_sets, tmp_path / "b", steps=4, model=guided, seed=5), torch.device("cpu")).run(resume=True)
    resumed.run(resume=True)
    assert resumed.step == straight.step == 4
    for (k, a), b in zip(straight.model.state_dict().items(), resumed.model.state_dict().values(), strict=True):
        assert torch.allclose(a.float(), b.float(), atol=1e-6), k
    sa, sb = straight.optimizer.state_dict()["state"], resumed.optimizer.state_dict()["state"]
    assert all(torch.allclose(sa[i]["exp_avg"], sb[i]["exp_avg"], atol=1e-7) for i in sa)
    rows = list(csv.DictReader(open(tmp_path / "b" / "log.csv")))
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4]
    assert (tmp_path / "b" / "val.csv").exists() and (tmp_path / "b" / "summary.json").exists()
    with pytest.raises(InputError, match="--resume"):
        Trainer(_cfg(tiny_sets, tmp_path / "b", steps=4, model=guided), torch.device("cpu")).run()


def test_export_ships_float32_weights_with_json_and_log(tiny_sets, tmp_path):
    Trainer(_cfg(tiny_sets, tmp_path / "run", steps=2), torch.device("cpu")).run()
    meta = export_weights(tmp_path / "run", tmp_path / "ship" / "w.pt")
    assert meta["steps"] == 2 and meta["samples_seen"] == 2 and meta["validation"]["step"] == 2
    model, info = load_checkpoint(tmp_path / "ship" / "w.pt")
    assert all(v.dtype == torch.float32 for v in model.state_dict().values() if v.is_floating_point())
    assert "optimizer" not in torch.load(tmp_path / "ship" / "w.pt", weights_only=False)
    assert (tmp_path / "ship" / "w.json").exists() and (tmp_path / "ship" / "w_log.csv").exists()


def test_schedule_and_presets_load():
    c = OptimConfig(lr=1e-3, warmup_steps=0, milestones=[0.5])
    assert learning_rate(0, 10, c) == 1e-3 and learning_rate(5, 10, c) == 5e-4
    for preset in ("train_synthetic", "train_synthetic_stage12", "train_dtu", "train_blendedmvs"):
        cfg = load_train_config(preset)
        assert cfg.data.crop[0] % 64 == 0 and cfg.train.steps > 0
    assert load_train_config("train_blendedmvs").data.num_views == 7
    with pytest.raises(ConfigError):
        load_train_config("train_nope")


def test_resume_allows_a_longer_budget_only_while_the_schedule_is_unchanged(tiny_sets, tmp_path):
    t = Trainer(_cfg(tiny_sets, tmp_path / "c", steps=4), torch.device("cpu"))
    t.paths.root.mkdir(parents=True)
    t.step = 2  # steps 0 and 1 ran at warm-up rates that do not depend on the budget
    t.save_state()
    longer = Trainer(_cfg(tiny_sets, tmp_path / "c", steps=100), torch.device("cpu"))
    longer.load_state()
    assert longer.step == 2
    t.step = 3  # step 2 was already past the first halving (0.6 * 4): a new budget would change it
    t.save_state()
    with pytest.raises(ConfigError, match="diverged"):
        Trainer(_cfg(tiny_sets, tmp_path / "c", steps=100), torch.device("cpu")).load_state()
    fewer = Trainer(_cfg(tiny_sets, tmp_path / "c", steps=4), torch.device("cpu"))
    fewer.train_set.samples = fewer.train_set.samples[:-1]
    with pytest.raises(ConfigError, match="training data"):
        fewer.load_state()


def test_train_command_runs_and_exports(tiny_sets, tmp_path):
    from mvs_pipeline.cli import main

    cfg = tmp_path / "t.yaml"
    cfg.write_text(f"""
data: {{root: {tiny_sets / 'train'}, num_views: 2, crop: [64, 64]}}
val: {{root: {tiny_sets / 'val'}}}
train: {{steps: 1, batch_size: 1, out_dir: {tmp_path / 'run'}, val_samples: 1, threads: 1}}
""")
    assert main(["train", "--config", str(cfg), "--device", "cpu", "--export", str(tmp_path / "w.pt")]) == 0
    assert (tmp_path / "w.json").exists()
    assert main(["train", "--config", str(cfg)]) != 0  # state exists: needs --resume
