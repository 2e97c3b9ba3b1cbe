"""The register image and the PLC handshake (DESIGN.md), as a protocol-free state machine.

``RegisterImage`` holds every register of the map (index = address) and is the
single source of truth that the Modbus servers (TCP and RTU) mirror on each
request.  The PLC's writes go through ``plc_write`` (edges of CONTROL); the
daemon changes the device block only through the methods below.  Everything
runs on the asyncio loop thread and no method awaits, so each call is atomic
for the masters: a reader never sees half a result.

Handshake (every command acts on the rising edge of its CONTROL bit):

- TRIGGER while READY: in the same request TRIGGER_ACK and BUSY are set,
  READY, RESULT_VALID and ACCEPT cleared, CYCLE_TAG latched.  When the cycle
  ends the whole result block is written, then RESULT_VALID and ACCEPT are set,
  DONE_TOGGLE flips, BUSY clears, READY sets.  TRIGGER falling clears
  TRIGGER_ACK; RESULT_ACK rising clears RESULT_VALID.
- ACQUIRED is raised when the cycle's frame has been exposed (the camera delivered a
  frame taken after the trigger), before the inspection runs and so always before
  RESULT_VALID: the robot may leave the camera then.  It clears like TRIGGER_ACK, when
  TRIGGER (or TEACH_REFERENCE for a teach) falls, and at the next accepted command; a
  cycle that got no frame (grab timeout, camera fault, no recipe) never raises it.
- TRIGGER or TEACH_REFERENCE while BUSY (or offline): MISSED_TRIGGER, nothing queued.
- RECIPE_LOAD: loads recipe RECIPE; ends with RECIPE_DONE (ACTIVE_RECIPE set)
  or RECIPE_FAILED + ERROR; both clear when RECIPE_LOAD falls.  While BUSY it
  fails at once with ERROR_CODE DEVICE_BUSY.
- TEACH_REFERENCE: a cycle whose measured pose becomes the recipe's reference;
  TEACH_DONE, cleared when the bit falls; failure sets ERROR.
- CLEAR_ERROR: clears ERROR, ERROR_CODE and MISSED_TRIGGER at once.
- Several views (VIEWS_EXPECTED > 1): the PLC writes VIEW with each TRIGGER (0, 1, ... in order).
  A non-final view ends with VIEW_DONE instead of RESULT_VALID (VIEW_ECHO names the view, BUSY
  clears, READY sets): the robot may move to the next view.  VIEW_DONE clears on RESULT_ACK rising
  and on the next TRIGGER.  The final view's result block carries the combined verdict, correction,
  TILT_DEG and PIN_OK.  A view out of order is answered with RESULT_VALID and RESULT_CODE
  VIEW_MISSING (ERROR_CODE VIEW_SEQUENCE); the part starts again at view 0.

ERROR does not block triggers: every trigger gets an answer (a reject with a
RESULT_CODE when the device cannot inspect), so a PLC never hangs on READY.
READY is also withheld while the inspector is behind (``hold_ready``); a trigger
then is answered at once with a TIMEOUT reject.
"""

from __future__ import annotations

import time
from enum import Enum
from typing import Callable

from service.modbus import registers as R
from service.modbus.registers import Control, ErrorCode, Status
from service.vision.result import InspectionResult


class Command(Enum):
    TRIGGER = "trigger"
    RECIPE_LOAD = "recipe_load"
    TEACH = "teach"


class RegisterImage:
    """All registers (0..165) plus the handshake; ``on_command(command, args)`` is called for accepted commands.

    ``args`` holds ``trigger_ns`` (``time.monotonic_ns()`` at the request), ``source`` (who wrote it),
    ``tag`` (the latched CYCLE_TAG) for triggers and teaches, and ``recipe`` for loads.
    """

    def __init__(self, *, word_order: str = "big", on_command: Callable[[Command, dict], None]):
        if word_order not in R.WORD_ORDERS:
            raise ValueError(f"word_order must be one of {R.WORD_ORDERS}, got {word_order!r}")
        self.word_order = word_order
        self.regs = [0] * R.DEVICE_BLOCK[1]
        self._on_command = on_command
        self.busy_since_ns: int | None = None
        self.ready_held = False  # READY withheld while the device cannot inspect in time
        self._put("TEST_F32", R.TEST_F32_VALUE)
        self._put("TEST_U32", R.TEST_U32_VALUE)

    # --- reading -------------------------------------------------------------------------------
    def get(self, name: str):
        return R.read(self.regs, name, self.word_order)

    def read(self, address: int, count: int) -> list[int] | None:
        """``count`` registers from ``address`` for a master; None when they leave the PLC or the device block."""
        for start, end in (R.PLC_BLOCK, R.DEVICE_BLOCK):
            if start <= address and address + count <= end and count > 0:
                return self.regs[address : address + count]
        return None

    @property
    def status(self) -> Status:
        return Status(self.regs[R.BY_NAME["STATUS"].address])

    def _put(self, name: str, value) -> None:
        f = R.BY_NAME[name]
        self.regs[f.address : f.address + f.count] = R.encode(f, value, self.word_order)

    def _flags(self, on: Status = Status(0), off: Status = Status(0)) -> None:
        a = R.BY_NAME["STATUS"].address
        self.regs[a] = int((Status(self.regs[a]) & ~off) | on)

    # --- the PLC side ------------------------------------------------------------------------
    def plc_write(self, address: int, values: list[int], *, source: str = "") -> bool:
        """Apply a master's write; False (refuse the request) when it touches anything outside 0..4.

        ``source`` (the master's address, e.g. ``10.0.0.5:50211``) travels with the commands it starts,
        so a teach or recipe load is logged with who asked for it.
        """
        start, end = R.PLC_BLOCK
        if address < start or address + len(values) > end or not values:
            return False
        before = self.regs[0]
        self.regs[address : address + len(values)] = [int(v) & 0xFFFF for v in values]
        if address == 0:
            self._control_changed(Control(before), Control(self.regs[0]), source)
        return True

    def _control_changed(self, old: Control, new: Control, source: str) -> None:
        rise, fall = new & ~old, old & ~new
        if Control.TRIGGER in fall:
            self._flags(off=Status.TRIGGER_ACK | Status.ACQUIRED)
        if Control.RESULT_ACK in rise:
            self._flags(off=Status.RESULT_VALID | Status.VIEW_DONE)
        if Control.RECIPE_LOAD in fall:
            self._flags(off=Status.RECIPE_DONE | Status.RECIPE_FAILED)
        if Control.TEACH_REFERENCE in fall:
            self._flags(off=Status.TEACH_DONE | Status.ACQUIRED)
        if Control.CLEAR_ERROR in rise:
            self._put("ERROR_CODE", ErrorCode.NONE)
            self._flags(off=Status.ERROR | Status.MISSED_TRIGGER)
        if Control.RECIPE_LOAD in rise:
            self._request(Command.RECIPE_LOAD, source)
        if Control.TEACH_REFERENCE in rise:
            self._request(Command.TEACH, source)
        if Control.TRIGGER in rise:
            self._request(Command.TRIGGER, source)

    def request(self, command: Command, *, source: str, recipe: int | None = None) -> bool:
        """A command from the device's own page (no CONTROL edge): the same checks and flags as the PLC's
        edge; ``recipe`` for a load (default: the RECIPE register).  False when refused (BUSY or offline)."""
        return self._request(command, source, recipe)

    def _request(self, command: Command, source: str, recipe: int | None = None) -> bool:
        if Status.BUSY in self.status or Status.ONLINE not in self.status:
            if command is Command.RECIPE_LOAD:
                self._flags(on=Status.RECIPE_FAILED)
                self.set_error(ErrorCode.DEVICE_BUSY)
            else:
                self._flags(on=Status.MISSED_TRIGGER)
            return False
        now = time.monotonic_ns()
        self.busy_since_ns = now
        self._flags(off=Status.ACQUIRED)  # from the previous cycle, if its bit was never dropped
        args: dict = {"trigger_ns": now, "source": source}
        if command is Command.RECIPE_LOAD:
            self._flags(on=Status.BUSY, off=Status.READY | Status.RECIPE_DONE | Status.RECIPE_FAILED)
            args["recipe"] = self.get("RECIPE") if recipe is None else recipe
        else:
            args["tag"] = self.get("CYCLE_TAG")
            if command is Command.TRIGGER:
                args["view"] = self.get("VIEW")
                off = Status.READY | Status.RESULT_VALID | Status.ACCEPT | Status.VIEW_DONE
                self._flags(on=Status.BUSY | Status.TRIGGER_ACK, off=off)
            else:
                self._flags(on=Status.BUSY, off=Status.READY | Status.TEACH_DONE)
        self._on_command(command, args)
        return True

    # --- the device side ---------------------------------------------------------------------
    def _ready(self) -> Status:
        """READY when online, idle and not held."""
        idle = Status.ONLINE in self.status and Status.BUSY not in self.status and not self.ready_held
        return Status.READY if idle else Status(0)

    def set_online(self, online: bool) -> None:
        """ONLINE (and READY when idle) on start; both off when the daemon stops."""
        if online:
            self._flags(on=Status.ONLINE)
            self._flags(on=self._ready())
        else:
            self._flags(off=Status.ONLINE | Status.READY)

    def hold_ready(self, held: bool) -> None:
        """Withhold READY (the inspector is behind) or give it back; triggers are still answered."""
        self.ready_held = held
        self._flags(on=Status.READY) if self._ready() else self._flags(off=Status.READY)

    def set_camera_ok(self, ok: bool) -> None:
        self._flags(on=Status.CAMERA_OK) if ok else self._flags(off=Status.CAMERA_OK)

    def set_error(self, code: ErrorCode) -> None:
        """Latch ERROR with ``code`` (the latest error wins) until the PLC sends CLEAR_ERROR."""
        self._put("ERROR_CODE", int(code))
        self._flags(on=Status.ERROR)

    def set_active_recipe(self, number: int) -> None:
        self._put("ACTIVE_RECIPE", number)

    def heartbeat(self) -> None:
        self.regs[R.BY_NAME["HEARTBEAT"].address] = (self.get("HEARTBEAT") + 1) & 0xFFFF

    def frame_acquired(self) -> None:
        """The cycle's frame is exposed: ACQ_ID +1 and ACQUIRED (the robot may move) while the command still runs."""
        self.regs[R.BY_NAME["ACQ_ID"].address] = (self.get("ACQ_ID") + 1) & 0xFFFF
        if self.busy_since_ns is not None:
            self._flags(on=Status.ACQUIRED)

    def _idle(self, on: Status = Status(0)) -> None:
        self.busy_since_ns = None
        self._flags(on=on, off=Status.BUSY)
        self._flags(on=self._ready())

    def set_views_expected(self, views: int) -> None:
        self._put("VIEWS_EXPECTED", views)

    def view_done(self, view: int) -> None:
        """A non-final view is measured: VIEW_ECHO, then VIEW_DONE; BUSY off, READY on (no RESULT_VALID)."""
        self._put("VIEW_ECHO", view)
        self._idle(on=Status.VIEW_DONE)

    def publish_result(self, result: InspectionResult, *, tag: int, cycle_ms: float, view: int = 0) -> int:
        """Write the whole result block, then RESULT_VALID + DONE_TOGGLE; returns the new RESULT_ID.

        Every value is computed before the first register changes, so a bad result
        raises without leaving half a block behind.
        """
        result_id = (self.get("RESULT_ID") + 1) & 0xFFFF
        values = [
            ("RESULT_ID", result_id),
            ("RESULT_CODE", int(result.code)),
            ("FAILED_PIN_COUNT", len(result.failed_pins)),
            ("CYCLE_MS", cycle_ms),
            ("MATCH_SCORE", result.match_score),
            ("WORST_PIN", result.worst_pin_score),
            ("CYCLE_TAG_ECHO", tag),
            ("VIEW_ECHO", view),
            ("TILT_DEG", result.tilt_deg),
            ("TILT_RX_DEG", result.correction_rx_deg),
            ("TILT_RY_DEG", result.correction_ry_deg),
            ("DZ_MM", result.correction_dz_mm),
        ]
        for value, names in (
            (result.correction_dx_mm, ("DX_MM", "DX_I16", "DX_I32")),
            (result.correction_dy_mm, ("DY_MM", "DY_I16", "DY_I32")),
            (result.correction_dtheta_deg, ("DTHETA_DEG", "DTHETA_I16", "DTHETA_I32")),
        ):
            values += [(name, value) for name in names]
        words = [(R.BY_NAME[name], R.encode(R.BY_NAME[name], value, self.word_order)) for name, value in values]
        bitmaps = (("PIN_OK_0", R.pin_bitmap({p.index: p.ok and p.checked for p in result.pins})),
                   ("PIN_CHECKED_0", R.pin_bitmap({p.index: p.checked for p in result.pins})))
        for f, w in words:
            self.regs[f.address : f.address + f.count] = w
        for name, bitmap in bitmaps:
            start = R.BY_NAME[name].address
            self.regs[start : start + 8] = bitmap
        toggled = (self.status ^ Status.DONE_TOGGLE) & Status.DONE_TOGGLE
        # a trigger nobody holds (from the page, or a PLC pulse already dropped) has no falling edge to clear its ack
        unheld = Status(0) if Control.TRIGGER in Control(self.regs[0]) else Status.TRIGGER_ACK
        self._flags(off=Status.DONE_TOGGLE | Status.ACCEPT | unheld)
        self._idle(on=Status.RESULT_VALID | toggled | (Status.ACCEPT if result.accept else Status(0)))
        return result_id

    def recipe_loaded(self, number: int) -> None:
        self.set_active_recipe(number)
        self._idle(on=Status.RECIPE_DONE)

    def recipe_failed(self, code: ErrorCode) -> None:
        self.set_error(code)
        self._idle(on=Status.RECIPE_FAILED)

    def teach_done(self) -> None:
        self._idle(on=Status.TEACH_DONE)

    def teach_failed(self, code: ErrorCode) -> None:
        self.set_error(code)
        self._idle()
