"""The CARLA leaderboard's sensor readings, checked: each function takes what `input_data` holds for one
sensor id and returns a plain value, or raises InputError naming the sensor, what was expected
and what was found (the agent turns that into a braking tick: carla_agent's docstring)."""

from __future__ import annotations

import math
import numbers

import numpy as np

from rtvla_edge.core.errors import InputError
from rtvla_edge.runtime.driving import MAX_SPEED_MPS

CAMERA_ID, SPEED_ID, GNSS_ID, IMU_ID = "rgb_front", "speed", "gps", "imu"
SENSOR_IDS = (CAMERA_ID, SPEED_ID, GNSS_ID, IMU_ID)

# The speedometer is signed: a car that rolls back while starting on a slope reads a few cm/s below
# zero. 1 m/s (3.6 km/h) backwards is more than rolling back; this agent never reverses, so a
# reading below it is a fault (which brakes), not a speed.
ROLLBACK_MPS = 1.0


def check_camera_frame(frame: object, height: int, width: int) -> np.ndarray:
    """A non-empty uint8 BGRA/BGR image of exactly the declared sensor's size (checked before OpenCV)."""
    if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] not in (3, 4):
        found = f"{frame.dtype} {frame.shape}" if isinstance(frame, np.ndarray) else type(frame).__name__
        raise InputError(f"input_data[{CAMERA_ID!r}]: expected a uint8 (H, W, 4) BGRA or (H, W, 3) BGR image, "
                         f"found {found}")
    if frame.size == 0:
        raise InputError(f"input_data[{CAMERA_ID!r}]: expected a {width}x{height} image, found an empty frame "
                         f"of shape {frame.shape}")
    if frame.shape[:2] != (height, width):
        raise InputError(f"input_data[{CAMERA_ID!r}]: expected the declared sensor's {width}x{height} (W x H), "
                         f"found {frame.shape[1]}x{frame.shape[0]}; frames are not resized to fit")
    return frame


def reading(input_data: object, sensor_id: str):
    """The data of `input_data[sensor_id]`, which CARLA's sensor interface delivers as (frame, data)."""
    if not isinstance(input_data, dict):
        raise InputError(f"input_data: expected a dict of sensor id -> (frame, data), "
                         f"found {type(input_data).__name__}")
    if sensor_id not in input_data:
        raise InputError(f"input_data: sensor {sensor_id!r} is missing (found {sorted(map(str, input_data))}); "
                         f"expected every id sensors() declares: {list(SENSOR_IDS)}")
    entry = input_data[sensor_id]
    if not isinstance(entry, (tuple, list)) or len(entry) != 2:
        raise InputError(f"input_data[{sensor_id!r}]: expected a (frame, data) pair, found {type(entry).__name__}")
    return entry[1]


def _numbers(sensor_id: str, data: object, length: int, meaning: str) -> np.ndarray:
    try:
        values = np.asarray(data, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"input_data[{sensor_id!r}]: expected {meaning}, found {type(data).__name__} ({exc})") from exc
    if values.shape != (length,):
        raise InputError(f"input_data[{sensor_id!r}]: expected {meaning}, found shape {values.shape}")
    return values


def speed_reading(data: object) -> float:
    """The speedometer's signed reading as a speed >= 0 m/s: rolling back (down to -ROLLBACK_MPS) is 0."""
    speed = data.get("speed") if isinstance(data, dict) else None
    if isinstance(speed, bool) or not isinstance(speed, numbers.Real) or not math.isfinite(speed):
        raise InputError(f"input_data[{SPEED_ID!r}]: expected {{'speed': m/s}} with a finite number, found {data!r}")
    if not -ROLLBACK_MPS <= speed <= MAX_SPEED_MPS:
        raise InputError(f"input_data[{SPEED_ID!r}]: expected a speed in [-{ROLLBACK_MPS:g}, {MAX_SPEED_MPS:g}] m/s "
                         f"(negative: rolling back), found {speed!r}")
    return max(float(speed), 0.0)


def gnss_reading(data: object) -> tuple[float, float]:
    lat, lon, _alt = _numbers(GNSS_ID, data, 3, "[lat, lon, alt]")
    if not (math.isfinite(lat) and math.isfinite(lon)):
        raise InputError(f"input_data[{GNSS_ID!r}]: expected a finite latitude and longitude, found {lat}, {lon}")
    return float(lat), float(lon)


def compass_reading(data: object) -> float | None:
    """The heading in radians, or None when the IMU reported NaN."""
    compass = _numbers(IMU_ID, data, 7, "[ax, ay, az, gx, gy, gz, compass]")[-1]
    if math.isnan(compass):
        return None
    if not math.isfinite(compass):
        raise InputError(f"input_data[{IMU_ID!r}]: expected a finite compass heading, found {compass}")
    return float(compass)
