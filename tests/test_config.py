from dataclasses import dataclass, field

import pytest

from mvs_pipeline.config import from_dict, load_config_file, merge_sections
from mvs_pipeline.errors import ConfigError
from mvs_pipeline.workspace import Workspace


@dataclass
class _Cfg:
    num: int = 3
    """How many."""
    scale: float = 1.0
    mode: str = "a"
    items: list[int] = field(default_factory=lambda: [1, 2])


def test_from_dict_defaults_and_override():
    cfg = from_dict(_Cfg, {"num": 5, "scale": 2})
    assert cfg.num == 5 and cfg.scale == 2.0 and cfg.items == [1, 2]


def test_unknown_key_lists_valid():
    with pytest.raises(ConfigError, match="valid keys: items, mode, num, scale"):
        from_dict(_Cfg, {"nmu": 5})


def test_bad_value():
    with pytest.raises(ConfigError, match="expected an integer"):
        from_dict(_Cfg, {"num": "five"})


def test_preset_files(tmp_path):
    (tmp_path / "base.yaml").write_text("sfm: {a: 1, b: 2}\n")
    (tmp_path / "child.yaml").write_text("base: base.yaml\nsfm: {b: 3}\n")
    assert load_config_file(tmp_path / "child.yaml") == {"sfm": {"a": 1, "b": 3}}
    assert merge_sections({"x": {"a": 1}}, {"x": {"b": 2}}) == {"x": {"a": 1, "b": 2}}
    with pytest.raises(ConfigError, match="unknown config preset"):
        load_config_file("no_such_preset")
    (tmp_path / "bad.yaml").write_text("sfm: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config_file(tmp_path / "bad.yaml")


def test_claim_stage_refuses_changed_config(tmp_path):
    ws = Workspace(tmp_path / "out")
    assert ws.claim_stage("views", {"num_views": 5}, overwrite=False) is True
    ws.write_summary("views", {"ok": 1})
    assert ws.claim_stage("views", {"num_views": 5}, overwrite=False) is False
    assert ws.is_done("views")
    with pytest.raises(ConfigError, match="changed: num_views"):
        ws.claim_stage("views", {"num_views": 3}, overwrite=False)
    assert ws.claim_stage("views", {"num_views": 3}, overwrite=True) is True
    assert not ws.is_done("views")
