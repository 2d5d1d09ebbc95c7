"""The model `primeify bench` measures: built, wrapped and routed, at its resolution.

One function for the command and for the memory probe's subprocesses (`primeify.bench.peak`), so that
the memory measured in a fresh process is that of the very model timed in the command's own.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from torch import nn

from ..adapters import Adapter, get_adapter
from ..errors import InputError

__all__ = ["BenchModel", "BenchSetupError", "prepare_bench"]


class BenchSetupError(InputError):
    """A combination of settings that cannot be measured (the command line reports it as a usage error)."""


@dataclass
class BenchModel:
    """A wrapped model ready to time, with what a reader of the table must know about it.

    Attributes:
        adapter: the backbone's adapter (runs the model, counts its tokens).
        model: the wrapped model, on its device, its policy set.
        description: which model it is (teacher, checkpoint, published size with random weights).
        mode: how its heads are routed (trained routers or a forced mix).
        height, width: the input resolution.
    """

    adapter: Adapter
    model: nn.Module
    description: str
    mode: str
    height: int
    width: int


def prepare_bench(backbone: str, *, weights: str | None = None, artifact: str | None = None, size: str | None = None,
                  preset: str | None = None, fractions: Sequence[float] | None = None, min_tokens: int | None = None,
                  without: Sequence[str] = (), device: str = "cpu", height: int | None = None,
                  width: int | None = None) -> BenchModel:
    """Build and wrap the model to benchmark.

    Args:
        backbone: the adapter's name.
        weights: a local checkpoint or teacher folder (default: the artifact's teacher, else the shipped trained
            teacher, else the tiny configuration).
        artifact: a trained artifact: the routed policy with its routers.
        size: a published configuration with random weights (`Adapter.full_model`); needs ``fractions``.
        preset: DA3's preset of a ``weights`` file that does not name it.
        fractions: force the routing mix (mean, surrogate, exact); exactly one of ``artifact`` and ``fractions``.
        min_tokens: every layer's gate (None: as built).
        without: top-level heads to drop from the model (e.g. ``point_head``).
        device: where the model runs.
        height, width: input size (default: the backbone's for checkpoints and sizes, a teacher's own, else 4 x 4
            patches).

    Raises:
        BenchSetupError: a combination that cannot be measured, named with its fix.
    """
    from ..model.surgery import prime_layers, set_policy, wrap
    from ..teachers.source import resolve_teacher

    if (artifact is None) == (fractions is None):
        raise BenchSetupError("give exactly one of --artifact DIR (trained routers) or --fractions m,s,e (forced routing mix)")
    if size is not None and (weights is not None or artifact is not None):
        raise BenchSetupError("--size builds a published configuration with random weights: drop --weights and --artifact")
    adapter = get_adapter(backbone, preset=preset)
    if not isinstance(adapter, Adapter):
        raise BenchSetupError(f"--backbone {backbone} is surgery-only: primeify cannot run it on its own")
    if size is not None:
        model, description = adapter.full_model(size)
        kind, resolution = "size", None
    else:
        record = None
        if artifact is not None and weights is None:
            from ..model.export import read_artifact

            record = read_artifact(artifact).summary.get("teacher")
        model, teacher = resolve_teacher(adapter, weights, record=record)
        description, kind, resolution = teacher["description"], teacher["kind"], teacher.get("resolution")
    model = model.to(device)
    children = [name for name, _ in model.named_children()]
    for name in without:  # e.g. MapAnything-style VGGT: point_head,track_head skipped (world points from depth)
        if name not in children:
            raise BenchSetupError(f"--without {name}: the model has no top-level module of that name; "
                                  f"it has {', '.join(children)}")
        setattr(model, name, None)
    if artifact is not None:
        wrap(model, backbone, artifact=artifact)
        mode = f"routed by the trained routers of {artifact}"
    else:
        wrap(model, backbone)
        set_policy(model, "fixed", fractions=tuple(fractions or ()))
        names = "mean/surrogate/exact" + ("/strided" if len(fractions or ()) == 4 else "")
        mode = (f"routing forced to fractions {names} = {'/'.join(map(str, fractions or ()))} "
                "(--fractions: untrained routers, so speed is meaningful, outputs are not)")
    if min_tokens is not None:
        for layer in prime_layers(model).values():
            layer.set_min_tokens(min_tokens)
    if height is None or width is None:
        if kind in ("checkpoint", "size"):
            if adapter.default_resolution is None:
                raise BenchSetupError(f"--backbone {backbone} has no default resolution: pass --height and --width")
            height, width = adapter.default_resolution
        else:
            height, width = resolution or (4 * adapter.patch_size,) * 2
    return BenchModel(adapter, model, description, mode, height, width)
