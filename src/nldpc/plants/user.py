"""Plants built by the user's own Python code, named in a config, and the checks they pass.

The protocol
------------
A config names a factory::

    [plant]
    type = "python"
    factory = "path/to/file.py:make_plant"     # or "package.module:make_plant"
    kwargs = { mass = 2.0 }                    # keyword arguments of make_plant

* A file path is taken relative to the working directory; the file is imported as a
  module of its own (dataclasses and relative imports of installed packages work).
* ``make_plant(**kwargs)`` returns either an :class:`nldpc.Plant` (e.g.
  ``nldpc.FunctionPlant(f, nx=..., nu=...)``, ``nldpc.ContinuousPlant(f_c, nx=..., nu=...,
  dt=...)`` or a subclass with its own ``step``) or a ``control.StateSpace`` (continuous
  systems are discretized with ``plant.dt`` and ``plant.discretization``).
* ``step(x, u)`` maps ``x: (batch, nx)``, ``u: (batch, nu)`` to ``(batch, nx)`` with torch
  operations only (no numpy, ``.item()`` or ``.detach()``), one row per sample.
* Its equilibrium is the origin, or the config gives the operating point in physical
  units, ``plant.x_e`` and ``plant.u_e``, and the library shifts the model: then
  ``step`` takes physical states and inputs and must satisfy ``f(x_e, u_e) = x_e``.

Each requirement is checked on a probe call before any training, with a message that
names the problem and the fix.
"""

from __future__ import annotations

import difflib
import hashlib
import importlib
import importlib.util
import sys
from collections.abc import Callable
from pathlib import Path

from .base import Plant

__all__ = ["load_user_plant", "resolve_callable", "code_digest", "PlantCodeError"]



class PlantCodeError(ValueError):
    """The user's plant code cannot be found, imported, pinned or called as the protocol asks.

    The run layer reports it as a :class:`~nldpc.run.config.ConfigError` naming the config field.
    """


def _import_file(path: Path, field: str, sha256: str | None = None):
    """Import ``path`` as a module of its own; with ``sha256``, only if its bytes have that digest.

    The bytes are read once and the hash is checked on the same bytes that are executed, so the
    file cannot change between the check and the import.
    """
    resolved = path.resolve()
    try:
        source = resolved.read_bytes()
    except OSError as exc:
        raise PlantCodeError(f"{field}: {str(path)!r} cannot be read: {exc}") from None
    digest = hashlib.sha256(source).hexdigest()
    if sha256 is not None and digest != sha256:
        raise PlantCodeError(
            f"{field}: {path} has sha256 {digest}, but plant.factory_sha256 pins {sha256}: the plant code changed "
            "since it was recorded (the weights were not trained on this code); refusing to import it")
    name = f"nldpc_user_{path.stem}_{hashlib.sha1(str(resolved).encode()).hexdigest()[:10]}"
    mod_spec = importlib.util.spec_from_file_location(name, resolved)
    if mod_spec is None or mod_spec.loader is None:
        raise PlantCodeError(f"{field}: {str(path)!r} cannot be imported as a Python module")
    module = importlib.util.module_from_spec(mod_spec)
    sys.modules[name] = module  # dataclasses and pickling look the module up here
    try:
        exec(compile(source, str(resolved), "exec"), module.__dict__)  # noqa: S102 - the user's own plant code
    except Exception as exc:  # noqa: BLE001 - user code, reported with context
        sys.modules.pop(name, None)
        raise PlantCodeError(f"{field}: importing {path} failed: {type(exc).__name__}: {exc}") from exc
    return module


def code_digest(spec: str) -> tuple[str | None, str | None]:
    """``(file, sha256)`` of the code a factory spec runs: the ``.py`` file, or an imported module's file.

    For ``"package.module:fn"`` the module must already be imported (``(None, None)`` otherwise, or
    for a module without a source file).
    """
    target = spec.rpartition(":")[0]
    if target.endswith(".py"):
        path = Path(target).resolve()
    else:
        module = sys.modules.get(target)
        origin = getattr(module, "__file__", None)
        if not origin:
            return None, None
        path = Path(origin).resolve()
    try:
        return str(path), hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return None, None


def resolve_callable(spec: str | None, *, field: str = "plant.factory", sha256: str | None = None) -> Callable:
    """The callable named by ``"file.py:name"`` or ``"package.module:name"``.

    Parameters
    ----------
    spec : str
    field : str, keyword-only
        How to name the spec in messages.
    sha256 : str, optional, keyword-only
        Pin: the file (or the module's source file) must have this SHA-256. A file is checked
        before it is imported; a module after (importing is what locates its file).

    Raises
    ------
    PlantCodeError
        If the spec is malformed, the file or module does not exist or fails to import, does not
        match ``sha256``, or the attribute is missing or not callable (listing what the module has).
    """
    if not spec or ":" not in spec:
        raise PlantCodeError(f"{field}: expected 'path/to/file.py:function' or 'package.module:function', got {spec!r}")
    target, _, attr = spec.rpartition(":")
    if not attr:
        raise PlantCodeError(f"{field}: {spec!r} names no function after the ':'")
    if target.endswith(".py"):
        path = Path(target)
        if not path.is_file():
            raise PlantCodeError(
                f"{field}: file {str(path)!r} does not exist (relative paths start at the working directory "
                f"{Path.cwd()}); fix the path or run from the folder it is relative to"
            )
        module = _import_file(path, field, sha256)
    else:
        try:
            module = importlib.import_module(target)
        except ImportError as exc:
            raise PlantCodeError(
                f"{field}: cannot import module {target!r}: {exc}; install the package, or name a file "
                "as 'path/to/file.py:function'"
            ) from None
        if sha256 is not None:
            where, digest = code_digest(spec)
            if digest != sha256:
                raise PlantCodeError(
                    f"{field}: module {target!r} ({where}) has sha256 {digest}, but plant.factory_sha256 pins "
                    f"{sha256}: the plant code changed since it was recorded; refusing to use it")
    fn = getattr(module, attr, None)
    if fn is None or not callable(fn):
        names = [n for n in dir(module) if not n.startswith("_") and callable(getattr(module, n))]
        lower = {n.lower(): n for n in names}
        near = [lower[n] for n in difflib.get_close_matches(attr.lower(), list(lower), n=1)]
        what = "no attribute" if fn is None else "an attribute that is not callable:"
        raise PlantCodeError(
            f"{field}: {target!r} has {what} {attr!r}"
            + (f" (did you mean {near[0]!r}?)" if near else "")
            + f"; its callables: {', '.join(names) or 'none'}"
        )
    return fn


def load_user_plant(spec: str | None, kwargs: dict | None = None, *, dt: float | None = None,
                    discretization: str | None = None, sha256: str | None = None) -> Plant:
    """Call the user's factory, convert a ``control.StateSpace``, and probe the plant.

    Parameters
    ----------
    spec : str
        ``"path/to/file.py:make_plant"`` or ``"package.module:make_plant"``.
    kwargs : dict, optional
        Keyword arguments of the factory.
    dt : float, optional, keyword-only
        Sampling time for a continuous-time StateSpace.
    discretization : {"zoh", "euler"}, optional, keyword-only
    sha256 : str, optional, keyword-only
        Pin of the factory's code (see :func:`resolve_callable`).

    Returns
    -------
    Plant

    Raises
    ------
    PlantCodeError
        If the factory cannot be found or called, returns something else than a Plant or
        StateSpace, or the plant fails the probe of :func:`probe_step`.
    """
    fn = resolve_callable(spec, sha256=sha256)
    try:
        plant = fn(**(kwargs or {}))
    except TypeError as exc:
        raise PlantCodeError(
            f"plant.kwargs: calling {spec} failed: {exc}; check plant.kwargs against its signature"
        ) from None
    except Exception as exc:  # noqa: BLE001 - the user's factory: named with its exception, never a traceback
        raise PlantCodeError(f"plant.factory: {spec} raised {type(exc).__name__}: {exc}") from None
    from .statespace import is_statespace, plant_from_statespace

    if is_statespace(plant):
        try:
            plant = plant_from_statespace(plant, dt=dt, method=discretization or "zoh")
        except ValueError as exc:
            raise PlantCodeError(f"plant.factory: {spec} returned a StateSpace: {exc} (set plant.dt)") from None
    if not isinstance(plant, Plant):
        raise PlantCodeError(
            f"plant.factory: {spec} returned {type(plant).__name__}, expected an nldpc.Plant or a "
            "control.StateSpace (wrap a function f(x, u) with nldpc.FunctionPlant(f, nx=..., nu=...))"
        )
    for attr in ("nx", "nu"):
        if not isinstance(getattr(plant, attr, None), int) or getattr(plant, attr) < 1:
            raise PlantCodeError(f"plant.factory: the plant from {spec} must set an integer {attr} >= 1")
    return plant
