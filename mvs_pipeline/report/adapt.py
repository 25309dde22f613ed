"""The report's adaptation section: what the self-check decided and why, the fine-tuning loss curve,
pseudo-label coverage per image, and before/after depth of the withheld images."""

from __future__ import annotations

import csv

from ..io.depthmap import load_map
from ..workspace import stem
from . import plots
from .html import Html, esc, figure, fmt, kv_table, note, table, tag

CANDIDATE_TITLES = {"teacher": "plane sweep (teacher)", "unadapted": "MVSTER, shipped weights",
                    "adapted": "MVSTER, adapted to this scene"}


def _loss_curve(path) -> bytes | None:
    """PNG of loss over steps from the fine-tuning log.csv, or None without rows."""
    if not path.is_file():
        return None
    with open(path, newline="", encoding="utf-8") as f:
        rows = [(int(r["step"]), float(r["loss"])) for r in csv.DictReader(f) if r.get("loss")]
    if not rows:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 2.6))
    ax.plot([r[0] for r in rows], [r[1] for r in rows], color="#2b6cb0")
    ax.set_xlabel("step")
    ax.set_ylabel("loss (pseudo-labels)")
    ax.grid(alpha=0.3)
    return plots._figure_png(fig)


def adapt_section(d) -> Html:
    """Section body; ``d`` is the report's RunData."""
    from .sections import _map_thumb

    s = d.summaries.get("adapt")
    if s is None:
        return note("Adaptation is off for this run (`--adapt` fine-tunes MVSTER on these photos first and "
                    "lets a self-check choose the depth method).", "info")
    ws, assets = d.ws, d.assets
    means = s.get("consistency", {})
    rows = [[esc(CANDIDATE_TITLES.get(k, k)), esc(f"{100 * v:.1f}%"),
             tag("b", "used by the depth stage") if k == s.get("winner") else ""] for k, v in means.items()]
    body = tag("p", esc("Self-check on the withheld images " + ", ".join(s.get("withheld", [])) +
                        ": share of pixels whose depth at least two source views agree with (1 px / 1 %). "
                        "The depth stage runs the winner, so adapting never does worse than the best of the three."))
    body += table(["candidate", "consistent pixels", ""], rows)
    times = s.get("times", {})
    train = s.get("train", {})
    body += kv_table([("fine-tuning steps", train.get("steps")), ("samples", train.get("samples")),
                      ("crop", train.get("crop")), ("start weights", train.get("init")),
                      *((k.replace("_s", " [s]"), fmt(v)) for k, v in times.items()),
                      ("budget [s]", s.get("budget_s"))])
    curve = _loss_curve(ws.adapt_train_dir / "log.csv")
    if curve is not None:
        body += figure(assets.add("adapt_loss.png", curve), "Fine-tuning loss on the pseudo-labels")
    cov = s.get("label_coverage", {})
    if cov:
        body += tag("h3", "Pseudo-label coverage per image")
        body += table(["image", "labelled pixels"],
                      [[esc(n), esc("withheld" if n in s.get("withheld", []) else f"{100 * c:.1f}%")]
                       for n, c in cov.items()])
    thumbs = []
    for name in s.get("withheld", [])[:3]:
        cells = [esc(name)]
        for key in ("teacher", "unadapted", "adapted"):
            path = ws.adapt_check_dir / key / f"{stem(name)}.depth.npy"
            if path.is_file():
                depth = load_map(path)
                cells.append(_map_thumb(assets, f"adapt_{key}_{stem(name)}.png", depth, "turbo", "depth"))
            else:
                cells.append(esc("-"))
        thumbs.append(cells)
    if thumbs:
        body += tag("h3", "Depth of the withheld images, before and after adapting")
        body += table(["image", *(CANDIDATE_TITLES[k] for k in ("teacher", "unadapted", "adapted"))], thumbs)
    return body
