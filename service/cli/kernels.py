"""``pinspect kernels [--compile]``: the matcher's compiled kernels (numba) and their on-disk cache.

The daemon warms the compiled form up in the background when a recipe loads and serves the numpy
form meanwhile: loading from numba's cache takes seconds, compiling (the first start after an
install or update) a minute with cycles 3-5x slower.  ``deploy/install.sh`` runs ``--compile`` with
the unit's ``NUMBA_CACHE_DIR`` so the first start only loads.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

from service.core.cli_support import Report, add_json_flag
from service.core.errors import UserError


def _cache_folder() -> Path | None:
    """Where numba keeps this install's kernels (``NUMBA_CACHE_DIR`` or ``__pycache__``), None without numba."""
    try:
        from service.vision.kernels import compiled
    except ImportError:
        return None
    return Path(compiled._fit_points._cache._cache_path)  # numba's FunctionCache: the folder it reads


def _as_on_the_box(folder: Path, root: Path) -> Path:
    """Rename a staged cache ``folder`` to the name numba gives it on the box: it names the folder after the
    sources' absolute path, which there lacks the staging ``root``."""
    from numba.core.caching import UserProvidedCacheLocator

    from service.vision.kernels import compiled

    staged = Path(os.path.abspath(compiled.__file__))  # as numba names it: absolute, links kept
    try:
        on_box = Path("/") / staged.relative_to(os.path.abspath(root))
    except ValueError:
        raise UserError(f"--staging-root {root}: the installed sources {staged} are not under it") from None
    target = folder.parent / UserProvidedCacheLocator.get_suitable_cache_subpath(str(on_box))
    if target != folder:
        shutil.rmtree(target, ignore_errors=True)
        folder.rename(target)
    return target


def _kernels(args) -> Report:
    from service.vision import kernels

    folder = _cache_folder()
    cached = sorted(p.name for p in folder.glob("compiled.*.nbi")) if folder is not None and folder.is_dir() else []
    data = {"cache_dir": str(folder) if folder else None, "cached_kernels": len(cached)}
    if not args.compile:
        where = f"cache {folder}: {len(cached)} kernels" if folder else "numba is not installed: the numpy form serves"
        return Report({**data, **kernels.status()}, where)
    if args.staging_root and not os.environ.get("NUMBA_CACHE_DIR"):
        raise UserError("--staging-root needs NUMBA_CACHE_DIR (the unit's cache folder, staged)")
    t0 = time.perf_counter()
    kernels.wait_for_compiled()
    seconds = time.perf_counter() - t0
    status = kernels.status()
    if args.staging_root and folder is not None and folder.is_dir():
        folder = _as_on_the_box(folder, Path(args.staging_root))
    data.update(status, seconds=round(seconds, 2), cache_dir=str(folder) if folder else None)
    if status["form"] == "compiled":
        text = f"kernels compiled (or loaded from {folder}) in {seconds:.1f} s"
    else:
        text = f"kernels: the numpy form serves ({status['state']}: {status['error']})"
    return Report(data, text, ok=status["state"] != "failed")


def add_commands(sub) -> None:
    """Register this group's commands on the ``pinspect`` sub-parser."""
    p = sub.add_parser("kernels", help="the compiled kernels' cache; --compile fills it (the installer does)")
    p.add_argument("--compile", action="store_true",
                   help="compile the kernels into numba's cache (NUMBA_CACHE_DIR) now, or load them from it")
    p.add_argument("--staging-root", metavar="DIR", help="with --compile: this install is staged under DIR and runs "
                                                         "on the box without it (install.sh --destdir)")
    add_json_flag(p)
    p.set_defaults(func=_kernels)
