"""``mvs-recon synth`` (synthetic training scenes), ``mvs-recon train`` and ``mvs-recon eval depth``."""

from __future__ import annotations

from pathlib import Path

import typer

from ..errors import ConfigError
from ..log import setup_console


def _parse_size(size: str) -> tuple[int, int]:
    try:
        h, w = (int(x) for x in size.lower().split("x"))
    except ValueError:
        raise ConfigError(f"--size must look like HEIGHTxWIDTH (e.g. 256x320), got {size!r}") from None
    if h < 16 or w < 16:
        raise ConfigError(f"--size {size} is too small (at least 16x16)")
    return h, w


def register(app: typer.Typer) -> None:
    from . import eval_app

    @app.command("synth")
    def synth(
        outdir: Path = typer.Argument(..., help="Folder for the scenes (scene_00000, ...)."),
        scenes: int = typer.Option(100, "--scenes", help="Number of scenes."),
        views: int = typer.Option(24, "--views", help="Views per scene."),
        seed: int = typer.Option(0, "--seed", help="Set seed; each scene is seeded by (seed, index)."),
        size: str = typer.Option("256x320", "--size", help="Image size HEIGHTxWIDTH."),
        start: int = typer.Option(0, "--start", help="Index of the first scene (split a set across runs)."),
        layout: str = typer.Option("any", "--layout", help="orbit, hemisphere, walk or any."),
        richness: float = typer.Option(1.0, "--richness", help=">1 = fewer low-texture surfaces."),
        orbit_span: float = typer.Option(0.0, "--orbit-span", help="Orbit arc in degrees (0 = random)."),
        orbit_elevation: float = typer.Option(0.0, "--orbit-elevation", help="Orbit elevation, degrees (0 = random)."),
        supersample: int = typer.Option(2, "--supersample", help="Anti-aliasing rays per pixel side."),
        image_format: str = typer.Option("jpg", "--format", help="jpg or png."),
        jpeg_quality: int = typer.Option(95, "--jpeg-quality", help="Highest JPEG quality."),
        photometric: float = typer.Option(1.0, "--photometric",
                                          help="Camera effects (exposure, white balance, vignetting, noise); 0 = off."),
    ) -> None:
        """Render procedural multi-view scenes with exact depth in the MVSNet layout."""
        from ..data.synthetic import LAYOUTS, SynthConfig, generate

        setup_console()
        h, w = _parse_size(size)
        if layout not in (*LAYOUTS, "any"):
            raise ConfigError(f"--layout must be one of {', '.join(LAYOUTS)} or any, got {layout!r}")
        if image_format not in ("jpg", "png"):
            raise ConfigError(f"--format must be jpg or png, got {image_format!r}")
        if scenes < 1 or views < 2:
            raise ConfigError("need --scenes >= 1 and --views >= 2")
        if photometric < 0:
            raise ConfigError(f"--photometric must be >= 0, got {photometric}")
        cfg = SynthConfig(height=h, width=w, views=views, supersample=supersample, image_format=image_format,
                          jpeg_quality=jpeg_quality, layout=layout, richness=richness, orbit_span=orbit_span,
                          orbit_elevation=orbit_elevation, photometric=photometric)
        generate(outdir, scenes, seed, cfg, start=start)

    @app.command("train")
    def train(
        config: str = typer.Option("train_synthetic", "--config", "-c",
                                   help="Training preset (train_synthetic, train_dtu, train_blendedmvs, "
                                        "train_synthetic_stage12) or YAML path."),
        resume: bool = typer.Option(False, "--resume", help="Continue the run in train.out_dir exactly."),
        device: str = typer.Option(None, "--device", help="auto, cpu or cuda (overrides train.device)."),
        steps: int = typer.Option(None, "--steps", help="Override train.steps (the schedule scales with it)."),
        out_dir: str = typer.Option(None, "--out", help="Override train.out_dir."),
        time_limit: float = typer.Option(None, "--time-limit", help="Override train.time_limit_s (seconds)."),
        export: Path = typer.Option(None, "--export", help="At the end, ship the weights to this .pt path "
                                    "(float32, no optimiser) with its .json and log CSV beside it."),
    ) -> None:
        """Train MVSTER (synthetic scenes by default; DTU / BlendedMVS with their presets)."""
        from ..log import add_file_log
        from ..stages.depth.mvster import resolve_device
        from ..training import Trainer, export_weights, load_train_config

        setup_console()
        cfg = load_train_config(config)
        if steps is not None:
            cfg.train.steps = steps
        if out_dir is not None:
            cfg.train.out_dir = out_dir
        if time_limit is not None:
            cfg.train.time_limit_s = time_limit
        dev = resolve_device(device or cfg.train.device)
        add_file_log(Path(cfg.train.out_dir) / "train.log")
        trainer = Trainer(cfg, dev)
        trainer.run(resume=resume)
        if export is not None:
            export_weights(Path(cfg.train.out_dir), export)

    @eval_app.command("depth")
    def eval_depth(
        pred_dir: Path = typer.Argument(..., help="Predicted depth maps (<name>.npy or .pfm)."),
        gt_dir: Path = typer.Argument(..., help="Ground-truth depth maps with the same names (0 = invalid)."),
        json_out: Path = typer.Option(None, "--json", help="Also write the metrics as JSON here."),
    ) -> None:
        """EPE, e1/e3 and relative thresholds of depth maps against ground truth."""
        import json

        from ..evaluation.depth import evaluate_dirs, format_table
        from ..io.atomic import write_text_atomic

        setup_console()
        res = evaluate_dirs(pred_dir, gt_dir)
        typer.echo(format_table(res, f"{res['final']['maps']} depth maps"))
        if json_out is not None:
            write_text_atomic(json_out, json.dumps(res, indent=1))
