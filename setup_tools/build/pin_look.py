"""How a straight pin looks on the part's own render (set-up time): the bar the device's pin check
(``service.vision.pins.metric``) looks for at each station, measured once per pin when the bundle is built."""

from __future__ import annotations

import numpy as np

from service.core.camera_model import CameraModel
from service.vision.pins.model import PinModel, pin_crop
from service.vision.pins.stations import bar_template, measure_bars, sample_stations


def calibrate_pin_look(image: np.ndarray, camera: CameraModel, cam_T_obj: np.ndarray, pin: PinModel) -> dict:
    """How a straight pin looks on a clean render at ``cam_T_obj``: ``bar_polarity``, ``bar_width_mm`` (at half
    height), ``bar_contrast`` (grey levels) and ``bar_profile`` (the template, see ``PinModel``)."""
    reach = 1.5 * pin.diameter_mm
    crop = pin_crop(image, camera, cam_T_obj, [pin], reach_mm=reach)
    best = {"bar_polarity": 1, "bar_width_mm": pin.diameter_mm, "bar_contrast": 0.0, "bar_profile": None}
    for polarity in (1, -1):
        probe = PinModel(pin.index, pin.base_mm, pin.tip_mm, pin.diameter_mm, pin.limit_mm, bar_polarity=polarity)
        st = sample_stations(crop, camera, cam_T_obj, [probe], reach_mm=reach, fractions=np.linspace(0.3, 0.9, 25))
        centre, width, contrast = measure_bars(st, np.full(len(st.s_mm), 2.0))
        # the bar of this polarity must sit on the pin (within a quarter of its diameter)
        on_pin = np.abs(centre) * st.mm_per_px < 0.25 * pin.diameter_mm
        if on_pin.sum() >= 3 and np.nanmedian(contrast[on_pin]) > best["bar_contrast"]:
            best = {"bar_polarity": polarity, "bar_width_mm": float(np.nanmedian(width[on_pin] * st.mm_per_px[on_pin])),
                    "bar_contrast": float(np.nanmedian(contrast[on_pin])), "bar_profile": bar_template(st, on_pin)}
    return best
