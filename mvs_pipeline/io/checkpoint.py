"""What an MVSTER checkpoint file is, checked without torch: for refusing a bad ``--weights`` in well
under a second, before any stage runs (importing torch alone takes over a second).

A torch checkpoint is either a zip archive (``torch.save`` since 1.6: ``<name>/data.pkl`` plus one
entry per tensor storage) or the legacy format (a pickle of a magic number, the protocol version and
system info, then the object). The object pickle is read by :class:`_StructureUnpickler`, which
resolves no global except plain containers (tensors and everything else become inert placeholders),
so nothing in the file is executed; only the structure is looked at: a dict with a ``model`` state
dict holding MVSTER's ``feature.*`` parameters. :func:`mvs_pipeline.models.checkpoint.load_checkpoint`
does the real, strict load in the depth stage.
"""

from __future__ import annotations

import collections
import io
import pickle
import zipfile
from pathlib import Path
from typing import Any

from ..errors import InputError

DEFAULT_WEIGHTS = Path(__file__).resolve().parent.parent / "weights" / "mvster_synth_v10.pt"
"""The MVSTER weights shipped in the package (used when no ``--weights`` is given)."""

_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C
_SAFE_GLOBALS = {
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "slice"): slice,
    ("builtins", "complex"): complex,
}


class _Placeholder:
    """Stands for any object the pickle would build from a global (tensors, storages, numpy scalars)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        pass

    def __setstate__(self, state: Any) -> None:
        pass


class _StructureUnpickler(pickle.Unpickler):
    """Unpickles containers for real and every other global as a :class:`_Placeholder`."""

    def find_class(self, module: str, name: str) -> Any:
        return _SAFE_GLOBALS.get((module, name), _Placeholder)

    def persistent_load(self, pid: Any) -> Any:
        return None


def _object_pickle(path: Path) -> bytes | io.BufferedIOBase:
    """The pickle stream of the saved object (zip: its data.pkl; legacy: after the three headers)."""
    if zipfile.is_zipfile(path):
        try:
            with zipfile.ZipFile(path) as archive:
                names = [n for n in archive.namelist() if n == "data.pkl" or n.endswith("/data.pkl")]
                if not names:
                    raise InputError(f"--weights {path} is a zip archive but not a torch checkpoint (no data.pkl "
                                     "inside); give an MVSTER .pt/.ckpt file")
                return archive.read(names[0])
        except (zipfile.BadZipFile, OSError) as exc:
            raise InputError(f"--weights {path}: cannot read the checkpoint archive ({exc})") from None
    with open(path, "rb") as head:
        if head.read(2) == b"PK":
            raise InputError(f"--weights {path} is a damaged zip archive (truncated download?); give a complete "
                             "MVSTER .pt/.ckpt file")
    stream = open(path, "rb")  # noqa: SIM115 - returned to the caller, which closes it
    try:
        if stream.read(1) != b"\x80":
            raise ValueError("not a pickle")
        stream.seek(0)
        if _StructureUnpickler(stream).load() != _LEGACY_MAGIC:
            raise ValueError("no torch magic number")
        _StructureUnpickler(stream).load()  # protocol version
        _StructureUnpickler(stream).load()  # system info
    except Exception:  # noqa: BLE001 - any unreadable header is the same user error
        stream.close()
        raise InputError(f"--weights {path} is not a torch checkpoint (neither a torch zip archive nor a legacy "
                         "torch pickle); give an MVSTER .pt/.ckpt file") from None
    return stream


def check_checkpoint_file(path: Path | str) -> None:
    """Raise InputError (one line) unless ``path`` is a readable torch checkpoint holding an MVSTER
    state dict. Reads only the object pickle (tens of KB), never the tensors; torch is not imported."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"checkpoint not found: {path}; pass an existing .pt file with --weights")
    try:
        source = _object_pickle(path)
        if isinstance(source, bytes):
            obj = _StructureUnpickler(io.BytesIO(source)).load()
        else:
            with source:
                obj = _StructureUnpickler(source).load()
    except InputError:
        raise
    except Exception as exc:  # noqa: BLE001 - a truncated or foreign pickle
        raise InputError(f"--weights {path}: cannot read the checkpoint ({type(exc).__name__}: {exc})"
                         .splitlines()[0]) from None
    if not isinstance(obj, dict) or not isinstance(obj.get("model"), dict):
        raise InputError(f"--weights {path} is not an MVSTER checkpoint (expected a dict with a 'model' state dict)")
    keys = [str(k).removeprefix("module.") for k in obj["model"]]
    if not any(k.startswith("feature.") for k in keys):
        raise InputError(f"--weights {path} holds a state dict without MVSTER's feature.* parameters; is it an "
                         "MVSTER checkpoint?")
