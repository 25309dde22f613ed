"""CLI command modules. Each defines ``register(app)`` adding its commands to the typer app
(:func:`~.registry.register_all` calls them all); here the help texts they share and ``eval_app``,
the shared ``mvs-recon eval ...`` group."""

from __future__ import annotations

import typer

CONFIG_HELP = "Preset (fast, default, high) or a YAML file with sections sfm, views, adapt, depth, fuse, mesh."
METHOD_HELP = "Depth method: mvster (the network) or planesweep (classical NCC plane sweep)."
WEIGHTS_HELP = "MVSTER checkpoint (default: the weights shipped in the package)."
ADAPT_HELP = ("Fine-tune MVSTER on these photos first (stage adapt); a self-check then picks plane sweep, "
              "MVSTER or the adapted MVSTER for the depth stage.")
EXECUTOR_HELP = "Where depth runs: local (this process) or ray (a Ray cluster; pip install 'mvs_pipeline[ray]')."
RAY_ADDRESS_HELP = "With --executor ray: the cluster's head HOST:PORT, or auto (an existing cluster only)."

SET_HELP = ("Any stage option: SECTION.KEY=VALUE, e.g. --set fuse.min_views=3 (repeatable; VALUE is YAML; "
            "`mvs-recon config --show` lists every key).")

eval_app = typer.Typer(help="Evaluate depth maps or point clouds against ground truth.", no_args_is_help=True)
