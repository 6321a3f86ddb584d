"""The logged-test format's columns and limits (CONTRACT.md section 1), importable without pandas: what the
simulator needs of the format (the road's tilt) and ``models.logio`` reads and writes."""

SAMPLE_RATE_HZ = 40.0
DT = 1.0 / SAMPLE_RATE_HZ
WHEELS = ("fl", "fr", "rl", "rr")
OMEGA_COLUMNS = tuple(f"omega_{w}" for w in WHEELS)
ESTIMATION_COLUMNS = ("t", "swa", *OMEGA_COLUMNS, "ax", "ay", "yaw_rate")
REGEN_COLUMNS = ("t", "swa", "vx")
EVALUATION_COLUMNS = ("vx", "vy")
LOG_COLUMNS = ("t", "swa", *OMEGA_COLUMNS, "ax", "ay", "yaw_rate", "vx", "vy")
# Optional road tilt (rad; absent = 0): bank > 0 left side up, grade > 0 uphill, relative to the car's heading. On
# a tilted road ax, ay are what the accelerometer reads: u' - v r + g sin(grade), v' + u r + g sin(bank) cos(grade).
TILT_COLUMNS = ("bank_rad", "grade_rad")
TILT_LIMIT_RAD = 0.6  # 34 deg: steeper than any road; 3 for a 3 deg bank is degrees for radians


__all__ = ["DT", "ESTIMATION_COLUMNS", "EVALUATION_COLUMNS", "LOG_COLUMNS", "OMEGA_COLUMNS", "REGEN_COLUMNS",
           "SAMPLE_RATE_HZ", "TILT_COLUMNS", "TILT_LIMIT_RAD", "WHEELS"]
