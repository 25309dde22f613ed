"""Progress on the terminal: the step bar of one long call sequence."""

from __future__ import annotations

from mvs_pipeline.log import Steps


def test_steps_counts_the_steps_it_was_told_about():
    steps = Steps("mesh", ["poisson", "texture", "exports"])
    steps.start("poisson")
    assert (steps.done, steps.current) == (0, "poisson")
    steps.start("texture")
    assert (steps.done, steps.current) == (1, "texture")
    steps.close()
    assert (steps.done, steps.current) == (3, None)
