"""The run report: ``build_report(ws)`` writes ``OUT/report.html`` from whatever the stages left.

Modules: ``data`` (tolerant readers of the workspace), ``sections`` (one function per section),
``plots`` (thumbnails, colour maps, camera plots), ``render`` (headless cloud and mesh previews),
``html`` (page building blocks), ``build`` (assembly).
"""

from .build import build_report

__all__ = ["build_report"]
