"""What an export reads and where it may write: a policy's checked actor, and files kept inside ``--out``.

Both formats (:mod:`khepera_lab.deploy.c_source`, :mod:`khepera_lab.deploy.onnx_model`) are built from an
:class:`ExportablePolicy`: the actor exactly as the numpy controller runs it (its checkpoint read with every
check :func:`~khepera_lab.controllers.ddpg.load_actor_checkpoint` makes: shapes, NaN weights, layer sizes,
feature names), plus a bound on its size, since the C form is compiled on the robot's toolchain and the
robot's flash is small.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from khepera_lab.controllers.ddpg import ActorSpec, CheckpointError, load_actor_checkpoint
from khepera_lab.model.assets import resolve_policy
from khepera_lab.model.validation import one_line, shown

MAX_PARAMETERS = 1_000_000
"""The most weights and biases an exported actor may hold (4 MB as float32; the shipped ones hold
about 70,000): a policy past it is refused rather than written as a source file of hundreds of MB."""
OUTPUT_NAMES = ("v_left", "v_right")
"""The exported function's outputs, in order (m/s)."""


class ExportError(ValueError):
    """A policy or an output folder an export refuses; the message is one line naming what is wrong."""


@dataclass(frozen=True)
class ExportablePolicy:
    """A checked actor: its spec (inputs, clipping, scale, output mapping) and its float32 layers."""

    source: str
    spec: ActorSpec
    layers: tuple[tuple[np.ndarray, np.ndarray], ...]
    """(weight out×in, bias out) per layer, float32, as stored in the checkpoint."""

    @property
    def inputs(self) -> int:
        return len(self.spec.observation_names)

    @property
    def widest(self) -> int:
        """The largest layer width (inputs included): the scratch the forward pass needs."""
        return max([self.inputs, *(w.shape[0] for w, _ in self.layers)])


def load_exportable(policy: str | Path) -> ExportablePolicy:
    """The policy a shipped name, a ``train`` folder or a ``.safetensors`` file names, checked."""
    try:
        path = resolve_policy(policy)
        actor = load_actor_checkpoint(path)
    except (OSError, CheckpointError) as error:
        raise ExportError(f"policy {shown(str(policy))}: {one_line(str(error), 300)}") from None
    layers = tuple((np.asarray(w, dtype=np.float32), np.asarray(b, dtype=np.float32)) for w, b in actor.layers)
    count = sum(w.size + b.size for w, b in layers)
    if count > MAX_PARAMETERS:
        raise ExportError(f"policy {shown(str(policy))}: {count} parameters, more than {MAX_PARAMETERS} exported")
    return ExportablePolicy(str(path), actor.spec, layers)


def output_folder(out: str | Path) -> Path:
    """``--out`` as a folder (created if missing), resolved; refuses a path that is a file."""
    folder = Path(out)
    if folder.exists() and not folder.is_dir():
        raise ExportError(f"--out {shown(str(out))} is not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise ExportError(f"--out {shown(str(out))}: {one_line(str(error), 200)}") from None
    return folder.resolve()


def write_inside(folder: Path, name: str, data: bytes) -> Path:
    """Write ``data`` to ``folder/name`` atomically, and only there: ``name`` is a plain file name, and a
    symbolic link already at that place is replaced, not followed."""
    if Path(name).name != name or name in ("", ".", ".."):
        raise ExportError(f"file name {shown(name)} is not a plain name")
    target = folder / name
    handle, temporary = tempfile.mkstemp(prefix=f".{name}.", dir=folder)
    try:
        with os.fdopen(handle, "wb") as stream:
            stream.write(data)
        os.replace(temporary, target)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return target
