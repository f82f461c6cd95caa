"""The car's stable machine codes: every refusal and every notice carries one.

Programs (the page, the RollE Pilot, MQTT clients) act on the code; people read the
text beside it. A code, once published here and in docs/interfaces.md, never changes
meaning; new ones may be added.
"""

from __future__ import annotations

import errno

from rolle.errors import UserError

# -- refusals: a request that changed nothing --
BAD_MESSAGE = "bad_message"  # malformed: not JSON, a bad field, too large, too deep, ...
UNKNOWN_TYPE = "unknown_type"  # a message type this car does not know
ANOTHER_PILOT = "another_pilot"  # another connection holds control
NO_MODEL = "no_model"  # autonomous mode needs an active model
MODEL_NOT_FOUND = "model_not_found"
BAD_MODEL = "bad_model"  # an upload or activation that fails validation
BAD_MODEL_OUTPUTS = (
    "bad_model_outputs"  # outputs neither [N,1] steering nor [N,2] steering,throttle
)
MODEL_ACTIVE = "model_active"  # the active model cannot be deleted
MODEL_SHIPPED = "model_shipped"  # a model shipped with RollE cannot be deleted
CALIBRATING = "calibrating"  # a calibration request refused; the text says why
STOP_LATCHED = "stop_latched"  # after a stop the throttle stays neutral until it is centred
NOT_SIM = "not_sim"  # a simulator-only request on a real car
RECORDING_FAILED = "recording_failed"
STORAGE = "storage"  # disk full, no file handles, a read-only data directory
BUSY = "busy"  # would slow a car that drives, or touches a run being recorded
NOT_FOUND = "not_found"
NOTHING_TO_UNDO = "nothing_to_undo"  # a run's exclusions have no earlier state to go back to
# HTTP's own refusals, before any request reaches the car
UNAUTHORIZED = "unauthorized"  # 401: no or a wrong token
FORBIDDEN_ORIGIN = "forbidden_origin"  # 403: a request from another site
TOO_LARGE = "too_large"  # 413: a body over its route's limit
NO_TRAINER = "no_trainer"  # training asked of a daemon without PyTorch and no trainer set
BAD_RUN = "bad_run"  # a run sent to a trainer that it cannot read (not a run zip, unsafe names)
TRAINER_LOST = "trainer_lost"  # the trainer ([trainer] url) cannot be reached or went away
TRAINER_FAILED = "trainer_failed"  # the trainer refused the work or its training failed

# -- failsafe notices: the car was stopped --
STOP_PRESSED = "stop_pressed"
NO_COMMAND = "no_command"  # the watchdog: no command for command_timeout_s
PILOT_DISCONNECTED = "pilot_disconnected"
PILOT_SILENT = "pilot_silent"  # a serial Pilot's readings stopped
MODEL_FAILED = "model_failed"
MODEL_STALLED = "model_stalled"  # an inference that did not finish in time
CAMERA_FAILED = "camera_failed"  # including a camera that stalls
BUS_FAULT = "bus_fault"
BROKER_LOST = "broker_lost"  # the MQTT pilot's broker connection dropped
SHUTDOWN = "shutdown"

REFUSALS = (
    BAD_MESSAGE,
    UNKNOWN_TYPE,
    ANOTHER_PILOT,
    NO_MODEL,
    MODEL_NOT_FOUND,
    BAD_MODEL,
    BAD_MODEL_OUTPUTS,
    MODEL_ACTIVE,
    MODEL_SHIPPED,
    CALIBRATING,
    STOP_LATCHED,
    NOT_SIM,
    RECORDING_FAILED,
    STORAGE,
    BUSY,
    NOT_FOUND,
    NOTHING_TO_UNDO,
    UNAUTHORIZED,
    FORBIDDEN_ORIGIN,
    TOO_LARGE,
    NO_TRAINER,
    BAD_RUN,
    TRAINER_LOST,
    TRAINER_FAILED,
)
FAILSAFES = (
    STOP_PRESSED,
    NO_COMMAND,
    PILOT_DISCONNECTED,
    PILOT_SILENT,
    MODEL_FAILED,
    MODEL_STALLED,
    CAMERA_FAILED,
    BUS_FAULT,
    BROKER_LOST,
    SHUTDOWN,
)


class Refused(UserError):
    """A request the car will not carry out. `code` is for programs, str() for people."""

    def __init__(self, code: str, text: str) -> None:
        super().__init__(text)
        self.code = code
        self.text = text


def storage_or(exc: OSError, other: str) -> str:
    """`storage` for the errors a user fixes by freeing space or handles, else `other`."""
    return STORAGE if exc.errno in _STORAGE_ERRNOS else other


_STORAGE_ERRNOS = {
    errno.ENOSPC,
    errno.EMFILE,
    errno.ENFILE,
    errno.EROFS,
    errno.EDQUOT,
    errno.EACCES,
}
