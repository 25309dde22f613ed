"""The incremental mapper's bounds, and photos that split into models that cannot be joined."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from mvs_pipeline.commands.recon import format_info
from mvs_pipeline.config import from_dict
from mvs_pipeline.errors import ConfigError
from mvs_pipeline.pipeline import run_stage
from mvs_pipeline.stages.sfm import mapping
from mvs_pipeline.stages.sfm import stage as sfm
from mvs_pipeline.workspace import Workspace

FAST = {"max_num_features": 2000}


class FakeToken:
    cancelled = False

    def cancel(self) -> None:
        self.cancelled = True


class Clock:
    now = 0.0

    def __call__(self) -> float:
        return self.now


def _watch(tmp_path: Path, limits: mapping.MappingLimits) -> tuple[mapping.MapperWatch, Path, Clock]:
    log = tmp_path / "colmap.log"
    log.write_bytes(b"earlier run: Keeping successful reconstruction\n")
    clock = Clock()
    return mapping.MapperWatch(limits, log, FakeToken(), clock=clock), log, clock


def _append(log: Path, text: str) -> None:
    with open(log, "ab") as f:
        f.write(text.encode())


def test_limits_scale_with_the_photos():
    cfg = sfm.SfmConfig()
    small, large = mapping.MappingLimits.from_config(cfg, 10), mapping.MappingLimits.from_config(cfg, 100)
    assert small.total_s == 60 + 10 * cfg.mapping_time_per_image
    assert large.total_s == 60 + 100 * cfg.mapping_time_per_image
    assert small.attempts_after(8) == 3 and large.attempts_after(40) == 20
    assert large.retry_s(10.0, 40) == 120.0 and large.retry_s(500.0, 40) == 500.0
    assert "at most 2060 s" in large.describe()
    assert mapping.MappingLimits.from_config(from_dict(sfm.SfmConfig, {"mapping_retry_time": 0}), 9).retry_s(5, 3) == 0
    with pytest.raises(ConfigError):
        from_dict(sfm.SfmConfig, {"mapping_time_per_image": 0})
    with pytest.raises(ConfigError):
        from_dict(sfm.SfmConfig, {"mapping_retry_attempts": -2})


def test_watch_lets_the_first_model_grow_then_bounds_the_retries(tmp_path):
    watch, log, clock = _watch(tmp_path, mapping.MappingLimits(20, 460.0, 1.0, 2.0, -1))
    watch.on_initial_pair()
    for _ in range(10):
        watch.on_next_image()
    clock.now = 100.0
    assert not watch.poll()  # the earlier run's line before the watch started does not count
    _append(log, "I... Keeping successful reconstruction\nI... Finding good initial image pair\n")
    assert not watch.poll() and watch.first == (100.0, 12)
    # 8 photos outside: max(1.0 x 100 s, 2 s x 8) = 100 s more, and max(3, 8 / 3) = 3 initial pairs
    for _ in range(3):
        _append(log, "I... Registering initial image pair #3 and #4\nI... Discarding reconstruction due to ")
        watch.on_initial_pair()
        assert not watch.poll()
        _append(log, "insufficient size\n")
    _append(log, "I... Registering initial image pair #5 and #6\n")
    assert watch.poll() and watch.token.cancelled and "retry attempt bound" in watch.stopped


def test_watch_time_bounds(tmp_path):
    watch, log, clock = _watch(tmp_path, mapping.MappingLimits(20, 460.0, 1.0, 2.0, -1))
    watch.on_initial_pair()
    clock.now = 50.0
    _append(log, "Keeping successful reconstruction\n")
    assert not watch.poll()
    clock.now = 99.0  # 18 photos outside a first model of 2 in 50 s: max(1.0 x 50 s, 2 s x 18) more
    assert not watch.poll()
    clock.now = 100.5
    assert watch.poll() and "retry time bound" in watch.stopped
    watch, log, clock = _watch(tmp_path, mapping.MappingLimits(20, 460.0, 1.0, 2.0, -1))
    clock.now = 461.0  # the first model still growing: only the whole bound stops it
    assert watch.poll() and watch.stopped.startswith("time bound of 460 s for 20 photos")


def _two_scenes(folder: Path, first: int = 12, second: int = 6) -> tuple[list[str], list[str]]:
    """Two renders that share no surface texture: ``first`` photos of one, ``second`` of the other."""
    from frame_fixtures import render_orbit

    render_orbit(folder, n=first)
    other = folder.parent / "other"
    render_orbit(other, n=second, seed=7)
    for path in sorted(other.iterdir()):
        path.rename(folder / f"b_{path.name}")
    shutil.rmtree(other)
    names = sorted(p.name for p in folder.iterdir())
    return [n for n in names if not n.startswith("b_")], [n for n in names if n.startswith("b_")]


def test_two_scenes_keep_the_larger_and_name_the_others(tmp_path):
    """The second scene forms a model of its own; the bound stops the mapper as it starts it (no retry
    allowed), the run keeps the larger scene and says why each photo of the other is left out."""
    larger, smaller = _two_scenes(tmp_path / "photos")
    ws = Workspace(tmp_path / "out")
    cfg = from_dict(sfm.SfmConfig, {**FAST, "mapping_retry_attempts": 0})
    summary = run_stage("sfm", ws, cfg, photos=tmp_path / "photos")
    assert summary["registered"] == larger
    assert sorted(summary["left_out_reasons"]) == smaller
    assert "retry attempt bound" in summary["mapping_stopped"]
    assert summary["model_photos"][0] == larger
    for name in smaller:
        assert "no verified match with the kept model" in summary["left_out_reasons"][name]["reason"]
    assert summary["rejoin"]["why"] == "every pair was matched"
    text = format_info(ws)
    assert f"left out ({len(smaller)}):" in text and f"{smaller[0]}: in " in text
    assert "mapping stopped early: retry attempt bound" in text


def test_two_scenes_unbounded_map_both(tmp_path, caplog):
    """With the default bounds the smaller scene is mapped as a second model, and reported as one: its
    photos named in one warning."""
    larger, smaller = _two_scenes(tmp_path / "photos", first=10, second=5)
    ws = Workspace(tmp_path / "out")
    with caplog.at_level("WARNING", logger="mvs_pipeline"):
        summary = run_stage("sfm", ws, from_dict(sfm.SfmConfig, FAST), photos=tmp_path / "photos")
    line = next(r.getMessage() for r in caplog.records if "model 2, 5 photo(s)" in r.getMessage())
    assert "no verified match with the kept model" in line and all(n in line for n in smaller)
    assert summary["registered"] == larger and summary["mapping_stopped"] is None
    assert summary["models"][:2] == [len(larger), len(smaller)]
    assert all(r["model"] == 2 and r["reason"].startswith(f"in model 2 ({len(smaller)} photos)")
               for r in summary["left_out_reasons"].values())


def test_global_adjustments_every_30_percent_of_growth_unless_overridden():
    options = mapping.mapper_options(sfm.SfmConfig(), 49)
    assert options.ba_global_frames_ratio == pytest.approx(mapping.GLOBAL_BA_GROWTH)
    assert options.ba_global_points_ratio == pytest.approx(mapping.GLOBAL_BA_GROWTH)
    mine = mapping.mapper_options(from_dict(sfm.SfmConfig, {"mapping": {"ba_global_frames_ratio": 1.1}}), 49)
    assert mine.ba_global_frames_ratio == pytest.approx(1.1)
    assert mine.ba_global_points_ratio == pytest.approx(mapping.GLOBAL_BA_GROWTH)
