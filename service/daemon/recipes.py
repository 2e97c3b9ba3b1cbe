"""Recipes: which bundle and inspector serve a recipe number, loaded with the store's fallbacks.

A recipe names a bundle file or a ``part`` of the bundle store (``service.bundle.store``); a part
follows the store's active version, and when that version does not load the last version that
loaded here serves instead (the failure still latched as BUNDLE_INVALID).  Loading runs on the
inspection thread (the inspector's set-up is CPU work); the daemon (``service.daemon.app``) applies
what ``RecipeBook.load`` returns to the register image, the metrics and the status.
"""

from __future__ import annotations

import asyncio
import functools
import gc
import logging
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from service.bundle.archive import Bundle, BundleError
from service.bundle.contract import view_count, view_manifest
from service.core.errors import UserError
from service.daemon import memory
from service.daemon.state import StateDir
from service.daemon.worker import Worker
from service.modbus.registers import ErrorCode

log = logging.getLogger("pinspect")


@dataclass
class ActiveRecipe:
    number: int
    bundle: Bundle
    inspector: Any
    reference_g_T_obj: np.ndarray | None  # taught 4x4 in-hand pose (mm), None = the bundle's nominal grasp
    part: str = ""  # from the bundle store: follows the part's active version
    pointer_mtime_ns: int | None = None  # the store's active pointer when this bundle was resolved
    views: int = 1  # views per part (VIEWS_EXPECTED)
    cameras: tuple | None = None  # views of different cameras: each view's camera id, all grabbed at one trigger
    pending: list = field(default_factory=list)  # the current part's views measured so far (several views)
    fallback: str = ""  # why the part's active version did not load (the last good one serves), "" when it did

    def view_size(self, view: int) -> tuple[int, int]:
        """(width, height) px of view ``view``'s own camera in the bundle."""
        cam = view_manifest(self.bundle.manifest, view)["camera"]
        return cam["width"], cam["height"]

    def camera_sizes(self, main_camera: str) -> dict[str, tuple[int, int] | None]:
        """Per camera id, the frame size this recipe takes from it: the size of the views it serves (None where
        they differ); a recipe of one camera takes every view from ``main_camera``."""
        ids = self.cameras or (main_camera,) * self.views
        sizes: dict[str, set] = {}
        for view, camera in enumerate(ids):
            sizes.setdefault(camera, set()).add(self.view_size(view))
        return {camera: next(iter(s)) if len(s) == 1 else None for camera, s in sizes.items()}


def _drop(serving: ActiveRecipe | None) -> None:
    """The serving inspector's arrays freed before a new one is built (on the inspection thread: no cycle runs
    meanwhile): two of the largest bundle the caps allow side by side peaked at 289 MiB = 303 MB, over the
    daemon's 300 MB.  A bundle that does not verify never gets here; one whose inspector cannot be built costs
    the serving one a rebuild (``RecipeBook._restore``)."""
    if serving is not None and serving.inspector is not None:
        serving.inspector = None
        gc.collect()
        memory.trim_heap()


def with_min_score(bundle: Bundle, min_score: float | None) -> Bundle:
    """The bundle as the recipe uses it: its search's minimum match score replaced by the recipe's, if given."""
    if min_score is None:
        return bundle
    return bundle.with_search(min_score=float(min_score))


class RecipeBook:
    """The config's recipes and the bundle store; ``await load(number, current)`` gives the recipe to serve."""

    def __init__(self, config: dict, store, *, inspector_factory: Callable[[Bundle], Any], worker: Worker,
                 io: Worker, state: StateDir, camera_ids):
        self.recipes = {r["number"]: r for r in config["recipes"]}
        self.store = store
        self.inspector_factory = inspector_factory
        self._inspect, self._io, self.state = worker, io, state
        self.camera_ids = frozenset(camera_ids)
        self.load_timeout_s = config["timeouts"]["recipe_load_s"]

    def pointer_mtime_ns(self, part: str) -> int | None:
        try:
            return self.store.pointer(part).stat().st_mtime_ns
        except OSError:
            return None

    def activation_changed(self, recipe: ActiveRecipe) -> bool:
        """True once per new activation of ``recipe``'s part (a bad one is tried once, not before every trigger)."""
        if not recipe.part:
            return False
        mtime = self.pointer_mtime_ns(recipe.part)
        if mtime == recipe.pointer_mtime_ns:
            return False
        recipe.pointer_mtime_ns = mtime
        return True

    async def load(self, number: int, current: ActiveRecipe | None) -> ActiveRecipe | ErrorCode:
        """Load ``number``'s bundle and inspector, or the ERROR_CODE why not (the caller keeps ``current``)."""
        recipe = self.recipes.get(number)
        if recipe is None:
            log.warning("recipe %d: not in the config (known: %s)", number, sorted(self.recipes) or "none")
            return ErrorCode.RECIPE_UNKNOWN
        part = recipe["part"]
        mtime = self.pointer_mtime_ns(part) if part else None  # before resolving: a later activation is seen
        path = recipe["bundle"] or part
        fallback: list[str] = []  # why the active version did not load, when the last good one serves instead
        serving = current  # its inspector goes before a new one is built (``_drop``), and comes back on a failure
        current = current if current is not None and current.number == number else None

        def open_bundle(file):
            bundle = self.store.read(file)
            if part and bundle.part_id != part:
                raise BundleError(f"{bundle.path}: holds part '{bundle.part_id}', not '{part}'")
            _drop(serving)
            inspector = self.inspector_factory(with_min_score(bundle, recipe["min_score"]))
            memory.trim_heap()  # the build's temporaries: freed, and not kept in the RSS either
            return bundle, inspector

        def load():
            if not part:
                return open_bundle(path)
            active = self.store.active_path(part)
            try:
                loaded = open_bundle(active)
            except Exception as e:  # the last version that loaded here serves rather than none
                last = self.store.loaded_path(part)
                if last is None or last == active:
                    raise
                fallback.append(f"{active}: {e}")
                if current and current.bundle.path == last:
                    return current.bundle, current.inspector if current.inspector is not None else self._inspector(current)
                return open_bundle(last)
            try:
                self.store.mark_loaded(part, loaded[0].version)
            except OSError as e:
                log.warning("recipe %d: could not record %s as loaded: %s", number, active, e)
            return loaded

        try:
            bundle, inspector = await self._inspect.run(load, timeout_s=self.load_timeout_s)
            reference = await self._io.run(functools.partial(self.state.teach_reference, number, part_id=bundle.part_id))
        except UserError as e:  # a bundle that does not verify, or a part with nothing active
            log.warning("recipe %d: %s", number, e)
            await self._restore(serving)
            return ErrorCode.BUNDLE_INVALID
        except asyncio.TimeoutError:
            log.warning("recipe %d: loading %s took longer than %s s", number, path, self.load_timeout_s)
            await self._restore(serving)  # queued behind the load still running: no inspection runs before it
            return ErrorCode.BUNDLE_INVALID
        except Exception as e:
            log.exception("recipe %d: the inspector could not be set up from %s", number, path)
            await self._restore(serving)
            return ErrorCode.INSPECTION_ERROR if not isinstance(e, OSError) else ErrorCode.BUNDLE_INVALID
        views, cameras = view_count(bundle.manifest), None
        ids = [bundle.manifest["inspection_pose"]["camera_id"]] + [v["camera_id"] for v in bundle.manifest["views"] or ()]
        if len(set(ids)) > 1:
            missing = [c for c in ids if c not in self.camera_ids]
            if len(set(ids)) != len(ids) or missing:
                why = (f"names camera(s) {', '.join(missing)} that the config lacks (camera.id, more_cameras)" if missing
                       else f"mixes views of one camera with views of others ({ids})")
                log.warning("recipe %d: %s %s", number, bundle.path, why)
                return ErrorCode.BUNDLE_INVALID
            cameras = tuple(ids)
        return ActiveRecipe(number, bundle, inspector, reference, part, mtime, views=views, cameras=cameras,
                            fallback=fallback[0] if fallback else "")

    def _inspector(self, r: ActiveRecipe):
        return self.inspector_factory(with_min_score(r.bundle, self.recipes[r.number]["min_score"]))

    async def _restore(self, serving: ActiveRecipe | None) -> None:
        """The serving recipe's inspector built again where ``_drop`` let it go and the new one did not load: it keeps
        serving, as before (the same bundle, already verified)."""
        if serving is not None and serving.inspector is None:
            serving.inspector = await self._inspect.run(self._inspector, serving)
            log.info("recipe %d: its inspector set up again from %s", serving.number, serving.bundle.path)

