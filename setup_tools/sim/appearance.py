"""Randomised appearance for test sets: materials, background and lights drawn per frame.

A matcher or pin check set up on the cell's own look must also hold on looks it
never saw (a real cell's plastic, metal, fingers and light are whatever they
are).  ``AppearanceRange.draw`` turns the cell's ``Lighting`` into one frame's
random look; the geometry, and so every truth value but the appearance, is
untouched.  Ranges are recorded in ``set.json``, the drawn values in each
frame's truth.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from setup_tools.sim.render import Light, Lighting, Material, Materials


@dataclass(frozen=True)
class AppearanceRange:
    """(min, max) per drawn quantity; shininess is drawn log-uniform (it is an exponent).

    ``background`` None: 0.05..0.6 in front lighting, 0.6..1.0 in backlight (a backlight stays bright).
    Light directions are uniform over the solid angle of a cone of ``light_cone_deg`` about the
    optical axis (None: the cell's own directions, as in a cell whose lights the cell file
    describes); powers are the cell's own times a factor from ``light_power``.  ``min_contrast``
    (radiance; 0.08 is 16 grey levels at exposure 1): a look whose leads or body stand out less from
    the background is drawn again, as a cell engineer would light a cell so that they do.
    """

    plastic_albedo: tuple[float, float] = (0.1, 0.9)
    plastic_specular: tuple[float, float] = (0.0, 0.5)
    plastic_shininess: tuple[float, float] = (4.0, 60.0)
    metal_albedo: tuple[float, float] = (0.5, 1.0)
    metal_specular: tuple[float, float] = (0.1, 1.0)
    metal_shininess: tuple[float, float] = (5.0, 200.0)
    fingers_albedo: tuple[float, float] = (0.02, 0.95)
    fingers_specular: tuple[float, float] = (0.0, 0.5)
    fingers_shininess: tuple[float, float] = (4.0, 60.0)
    background: tuple[float, float] | None = None
    light_cone_deg: float | None = 40.0
    light_power: tuple[float, float] = (0.5, 1.5)
    min_contrast: float = 0.08

    def background_range(self, mode: str) -> tuple[float, float]:
        if self.background is not None:
            return self.background
        return (0.05, 0.6) if mode == "front" else (0.6, 1.0)

    def draw(self, rng: np.random.Generator, base: Lighting) -> Lighting:
        """One frame's look: ``base`` (the cell's lighting, its light count and shading model kept) with
        every material, the background and each light's direction and power drawn."""

        def material(prefix: str) -> Material:
            lo, hi = getattr(self, f"{prefix}_shininess")
            return Material(
                albedo=float(rng.uniform(*getattr(self, f"{prefix}_albedo"))),
                specular=float(rng.uniform(*getattr(self, f"{prefix}_specular"))),
                shininess=float(np.exp(rng.uniform(np.log(lo), np.log(hi)))),
            )

        def light(cell_light: Light) -> Light:
            if self.light_cone_deg is None:
                return replace(cell_light, power=float(cell_light.power * rng.uniform(*self.light_power)))
            cos_min = np.cos(np.radians(self.light_cone_deg))
            off_axis, around = float(np.degrees(np.arccos(rng.uniform(cos_min, 1.0)))), float(rng.uniform(0.0, 360.0))
            return Light(off_axis_deg=off_axis, around_deg=around,
                         power=float(cell_light.power * rng.uniform(*self.light_power)))

        mats = Materials(plastic=material("plastic"), metal=material("metal"), fingers=material("fingers"))

        lights = tuple(light(cell_light) for cell_light in base.active_lights)
        background = float(rng.uniform(*self.background_range(base.mode)))
        return replace(base, materials=mats, lights=lights, background=background)
