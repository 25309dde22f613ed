"""pycolmap plumbing: its log goes to OUT/sfm/colmap.log while ours (and our progress bars) stay on the terminal."""

from __future__ import annotations

import os
import sys

from mvs_pipeline.log import logger, setup_console
from mvs_pipeline.stages.sfm.colmap import CallbackProgress, colmap_log


def test_colmap_log_takes_the_descriptor_and_leaves_python_output_on_the_terminal(tmp_path, capfd):
    log = tmp_path / "sfm" / "colmap.log"
    handlers, propagate, level = list(logger.handlers), logger.propagate, logger.level
    setup_console()  # the console handler of the CLI (writes to sys.stderr as it is at each line)
    try:
        with colmap_log(log):
            os.write(2, b"I20261221 glog line from C++\n")
            print("a progress bar line", file=sys.stderr)
            logger.info("our own log line")
        print("after the block", file=sys.stderr)
    finally:
        logger.handlers[:], logger.propagate = handlers, propagate
        logger.setLevel(level)
    text = log.read_text()
    err = capfd.readouterr().err
    assert "glog line from C++" in text
    assert "a progress bar line" not in text and "our own log line" not in text
    assert "a progress bar line" in err and "our own log line" in err and "after the block" in err
    assert "glog line" not in err


def test_callback_progress_counts_up_to_its_total():
    bar = CallbackProgress(3, "test")
    for _ in range(5):
        bar()
    bar.close()
    assert bar.count == 3
