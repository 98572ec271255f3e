"""The robot's electrical draw in the physics world: what the paper's hardware power figures measure
(P = V * I from the pack), as opposed to the simulation's mechanical |tau qdot|.

Per servo, from its output torque tau (N m) and speed w (rad/s), at supply voltage V:
* the motor current behind the gearbox, I_m = tau / k_t (k_t: output-referred torque constant),
  holding or moving: copper loss R I_m^2 = ``hold_w_per_nm2`` * tau^2;
* the back-EMF term: the mechanical power the motor delivers, |tau w|, divided by the drive-train
  efficiency (gearbox and H-bridge: ``mech_efficiency``) - the speed term of V I = R I^2 + k_e w I;
* the servo's own electronics, ``servo_idle_a`` each;
and the boards (UNO Q, two Waveshare drivers, IMU): ``board_w``.
Supply current: I = (R I_m^2 + |tau w| / eta) / V + idle. No regeneration (the H-bridge burns braking).

The constants are FITTED (``bench paper`` runs the conditions and prints the least-squares fit,
bench/paper.py ``fit``) to the paper's hardware table: standing power sprung
and unsprung at payloads 0 / 1.25 / 2.5 / 3.25 / 3.75 kg and the walking power behind CoT 6.22 at 0.2
m/s (commanded; 0.163 m/s measured, 3.0 kg): the torques are this simulation's, the powers the paper's.
APPROX: a fit, not a measurement; the fit's error per point is in the README ("Electrical model").
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ElectricalModel:
    board_w: float            # W, everything but the servos' motors
    servo_idle_a: float       # A per servo, electronics (included in the fit through board_w: 0 here)
    hold_w_per_nm2: float     # W per (N m)^2 per servo: copper loss R / k_t^2
    mech_efficiency: float    # mechanical power out / electrical power in while driving

    def servo_power_w(self, tau: float, w: float) -> float:
        return self.hold_w_per_nm2 * tau * tau + abs(tau * w) / self.mech_efficiency

    def servo_current_a(self, tau: float, w: float, volts: float) -> float:
        return self.servo_idle_a + self.servo_power_w(tau, w) / max(volts, 1.0)


# bench paper's fit (7 conditions that stood: sprung 0-3.75 kg, unsprung 0 kg, the 0.2 m/s walk; rms error
# 39 %, dominated by unsprung 0 kg: 1.5 W modelled vs 15 W measured); APPROX. The drive efficiency rests on
# the one walking point, so it moves with the demo gait: the refit with the tuned demo gives 0.37 (board and
# hold unchanged). Kept at 0.33: the tuned demo was tuned with it (tools/tune_demo_gait.py runs with these
# constants: the battery sags with the current they give, and the servos' torque with it), so changing it
# means re-tuning and refitting together.
ELECTRICAL = ElectricalModel(board_w=1.34, servo_idle_a=0.0, hold_w_per_nm2=0.08, mech_efficiency=0.33)
