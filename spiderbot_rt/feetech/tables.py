"""Control tables of the STS (ST3215) and SCS (SC15) families, as data.

Addresses, sizes, areas and sign bits are from ../shared/notes/feetech-protocol.md (LeRobot, rustypot,
Feetech's memory-table pages). Code above this module addresses registers by name only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

EEPROM = "eeprom"
RAM = "ram"
FACTORY = "factory"

BROADCAST_ID = 0xFE
MAX_ID = 253

# Feetech's own baud-code table (FTPy, FTLinux, VAS). LeRobot and rustypot map 5..7 differently; the
# firmware documentation is the authority here.
BAUD_CODES: dict[int, int] = {
    0: 1_000_000,
    1: 500_000,
    2: 250_000,
    3: 128_000,
    4: 115_200,
    5: 76_800,
    6: 57_600,
    7: 38_400,
}
BAUD_TO_CODE = {baud: code for code, baud in BAUD_CODES.items()}

# Status error bits (byte 4 of a status packet, register 65).
ERROR_BITS: dict[int, str] = {
    0x01: "voltage",
    0x02: "angle_sensor",
    0x04: "overheat",
    0x08: "overcurrent",
    0x20: "overload",
}


def decode_error_bits(bits: int) -> list[str]:
    names = [name for mask, name in ERROR_BITS.items() if bits & mask]
    reserved = bits & ~sum(ERROR_BITS)
    if reserved:
        names.append(f"reserved(0x{reserved:02X})")
    return names


@dataclass(frozen=True)
class Register:
    name: str
    address: int
    size: int
    area: str
    writable: bool = True
    sign_bit: int | None = None  # sign-magnitude sign bit, None for unsigned


def _table(*regs: Register) -> dict[str, Register]:
    return {r.name: r for r in regs}


R = Register
_COMMON_HEAD = (
    R("firmware_major", 0, 1, EEPROM, False),
    R("firmware_minor", 1, 1, EEPROM, False),
    R("end", 2, 1, EEPROM, False),
    R("model_number", 3, 2, EEPROM, False),
    R("id", 5, 1, EEPROM),
    R("baud_rate", 6, 1, EEPROM),
    R("return_delay", 7, 1, EEPROM),
    R("status_return_level", 8, 1, EEPROM),
    R("min_angle_limit", 9, 2, EEPROM),
    R("max_angle_limit", 11, 2, EEPROM),
    R("max_temperature", 13, 1, EEPROM),
    R("max_voltage", 14, 1, EEPROM),
    R("min_voltage", 15, 1, EEPROM),
    R("max_torque", 16, 2, EEPROM),
    R("phase", 18, 1, EEPROM),
    R("unloading_condition", 19, 1, EEPROM),
    R("led_alarm_condition", 20, 1, EEPROM),
    R("p_coefficient", 21, 1, EEPROM),
    R("d_coefficient", 22, 1, EEPROM),
    R("i_coefficient", 23, 1, EEPROM),
    R("min_startup_force", 24, 2, EEPROM),
    R("cw_dead_zone", 26, 1, EEPROM),
    R("ccw_dead_zone", 27, 1, EEPROM),
)
_COMMON_RAM = (
    R("torque_enable", 40, 1, RAM),
    R("acceleration", 41, 1, RAM),
    R("goal_time", 44, 2, RAM, sign_bit=10),
    R("goal_speed", 46, 2, RAM, sign_bit=15),
    R("present_speed", 58, 2, RAM, False, sign_bit=15),
    R("present_load", 60, 2, RAM, False, sign_bit=10),
    R("present_voltage", 62, 1, RAM, False),
    R("present_temperature", 63, 1, RAM, False),
    R("registered", 64, 1, RAM, False),
    R("status", 65, 1, RAM, False),
    R("moving", 66, 1, RAM, False),
)

STS_TABLE: dict[str, Register] = _table(
    *_COMMON_HEAD,
    R("protection_current", 28, 2, EEPROM),
    R("angular_resolution", 30, 1, EEPROM),
    R("homing_offset", 31, 2, EEPROM, sign_bit=11),
    R("operating_mode", 33, 1, EEPROM),
    R("protective_torque", 34, 1, EEPROM),
    R("protection_time", 35, 1, EEPROM),
    R("overload_torque", 36, 1, EEPROM),
    R("speed_p_coefficient", 37, 1, EEPROM),
    R("overcurrent_time", 38, 1, EEPROM),
    R("speed_i_coefficient", 39, 1, EEPROM),
    *_COMMON_RAM,
    R("goal_position", 42, 2, RAM, sign_bit=15),
    R("torque_limit", 48, 2, RAM),
    R("lock", 55, 1, RAM),
    R("present_position", 56, 2, RAM, False, sign_bit=15),
    R("target_position", 67, 2, RAM, False),
    R("present_current", 69, 2, RAM, False, sign_bit=15),
    R("max_acceleration", 85, 1, FACTORY),
)

SCS_TABLE: dict[str, Register] = _table(
    *_COMMON_HEAD,
    R("protective_torque", 37, 1, EEPROM),
    R("protection_time", 38, 1, EEPROM),
    R("overload_torque", 39, 1, EEPROM),
    *_COMMON_RAM,
    R("goal_position", 42, 2, RAM),  # unsigned 0..1023 on SCS
    R("lock", 48, 1, RAM),
    R("present_position", 56, 2, RAM, False),
)


@dataclass(frozen=True)
class Family:
    name: str
    big_endian: bool
    table: dict[str, Register] = field(repr=False)
    supports_sync_read: bool
    supports_broadcast_ping: bool
    memory_size: int

    def register(self, name: str) -> Register:
        try:
            return self.table[name]
        except KeyError:
            raise KeyError(f"{self.name.upper()} servos have no register {name!r}") from None


STS = Family("sts", big_endian=False, table=STS_TABLE, supports_sync_read=True,
             supports_broadcast_ping=True, memory_size=87)
SCS = Family("scs", big_endian=True, table=SCS_TABLE, supports_sync_read=False,
             supports_broadcast_ping=False, memory_size=70)


@dataclass(frozen=True, repr=False)
class Model:
    """A servo model: family, model number, resolution and factory defaults (register name -> value)."""

    name: str
    family: Family
    model_number: int
    counts_per_rev: float     # counts for a full 360 degrees (SC15: 1024 counts span 215 degrees)
    position_max: int         # highest raw position count
    max_speed_counts_s: float  # no-load speed at nominal voltage, for the simulator and sanity checks
    defaults: dict[str, int] = field(default_factory=dict, repr=False)
    # every model number this model is known to report (variants), with where the number comes from
    variants: dict[int, str] = field(default_factory=dict, repr=False)
    # counts per revolution: the range the sources give (min, max); counts_per_rev is the value used
    # until ``calibrate scale`` measures it on the robot
    counts_per_rev_range: tuple[float, float] = (0.0, 0.0)

    def __repr__(self) -> str:
        return f"Model({self.name})"

    @property
    def counts_per_rad(self) -> float:
        return self.counts_per_rev / (2 * math.pi)

    @property
    def center(self) -> int:
        return (self.position_max + 1) // 2


ST3215 = Model(
    "st3215", STS, model_number=777, counts_per_rev=4096, position_max=4095, max_speed_counts_s=3000.0,
    defaults={
        "firmware_major": 3, "firmware_minor": 10, "end": 0, "id": 1, "baud_rate": 0, "return_delay": 0,
        "status_return_level": 1, "min_angle_limit": 0, "max_angle_limit": 4095, "max_temperature": 70,
        "max_voltage": 140, "min_voltage": 40, "max_torque": 1000, "phase": 12, "unloading_condition": 44,
        "led_alarm_condition": 47, "p_coefficient": 32, "d_coefficient": 32, "i_coefficient": 0,
        "min_startup_force": 16, "cw_dead_zone": 1, "ccw_dead_zone": 1, "protection_current": 511,
        "angular_resolution": 1, "homing_offset": 0, "operating_mode": 0, "protective_torque": 20,
        "protection_time": 200, "overload_torque": 80, "speed_p_coefficient": 10, "overcurrent_time": 200,
        "speed_i_coefficient": 10, "torque_enable": 0, "acceleration": 0, "goal_position": 0,
        "goal_time": 0, "goal_speed": 0, "torque_limit": 1000, "lock": 1, "max_acceleration": 254,
    },
    variants={777: "ST3215 / STS3215 (LeRobot, Feetech memory table)"},
    counts_per_rev_range=(4096.0, 4096.0),  # 4096 steps per 360 degrees: magnetic encoder, all sources agree
)

# SC15 / SCS15: the model number 1295 (bytes 5, 15 read big-endian) is inferred, not verified on hardware;
# 215 degrees per 1024 counts follows Feetech's SCS15 datasheet (Waveshare says 180).
SC15 = Model(
    "sc15", SCS, model_number=1295, counts_per_rev=1024 * 360 / 215, position_max=1023,
    max_speed_counts_s=1400.0,
    defaults={
        "firmware_major": 2, "firmware_minor": 3, "end": 1, "id": 1, "baud_rate": 0, "return_delay": 0,
        "status_return_level": 1, "min_angle_limit": 0, "max_angle_limit": 1023, "max_temperature": 80,
        "max_voltage": 90, "min_voltage": 50, "max_torque": 1000, "phase": 0, "unloading_condition": 37,
        "led_alarm_condition": 37, "p_coefficient": 15, "d_coefficient": 0, "i_coefficient": 0,
        "min_startup_force": 0, "cw_dead_zone": 2, "ccw_dead_zone": 2, "protective_torque": 20,
        "protection_time": 200, "overload_torque": 80, "torque_enable": 0, "acceleration": 0,
        "goal_position": 512, "goal_time": 0, "goal_speed": 0, "lock": 1,
    },
    variants={1295: "SC15 / SCS15 (bytes 05 0F; inferred)", 2319: "SCS15-2 (bytes 09 0F; Feetech FD lists)"},
    # 215 deg/1024 (Feetech SCS15 datasheet) .. 180 deg/1024 (Waveshare/Spotpear SC15 pages): 16 % apart
    counts_per_rev_range=(1024 * 360 / 215, 1024 * 360 / 180),
)

MODELS: dict[str, Model] = {m.name: m for m in (ST3215, SC15)}
MODELS_BY_NUMBER: dict[int, Model] = {n: m for m in MODELS.values() for n in (m.model_number, *m.variants)}

# Model numbers known per protocol family, including models this robot does not use: a number seen on
# the bus is named (and warned about) rather than refused; only the wrong protocol is refused.
KNOWN_MODEL_NUMBERS: dict[str, dict[int, str]] = {
    "sts": {777: "st3215", 2825: "sts3250 (LeRobot)"},
    "scs": {1295: "sc15", 2319: "sc15 (SCS15-2 variant)", 1284: "scs0009 (LeRobot)"},
}


def identify_model(family: Family, number: int) -> tuple[Model | None, str]:
    """(the model this robot knows for ``number`` in ``family``, a description). The model is None for a
    number that is unknown or belongs to a model the robot does not use."""
    desc = KNOWN_MODEL_NUMBERS.get(family.name, {}).get(number)
    model = MODELS_BY_NUMBER.get(number)
    if model is not None and model.family is family:
        return model, model.variants.get(number, desc or model.name)
    return None, desc or f"unknown {family.name.upper()} model number {number}"


def model_by_name(name: str) -> Model:
    try:
        return MODELS[name.lower()]
    except KeyError:
        raise KeyError(f"unknown servo model {name!r} (known: {', '.join(MODELS)})") from None
