"""Engineering units on the wire <-> SI units in ROS, for the I/O modules of Section 3.6."""

from dataclasses import dataclass
import math

from ..core import thesis


@dataclass(frozen=True)
class Scaling:
    """Engineering units on the wire <-> SI units in ROS (docs/protocol.md, "Scaling").

    AO0 (NI 9264, ±10 V) drives the LA75C input: piezo volts = amp_gain × AO volts, and the
    amplifier accepts −1…+7.5 V (Section 3.6), i.e. −20…+150 V at the piezo. AI0 (NI 9239,
    ±10 V) reads the ILD2300 laser, AI1 the SG75 strain-gauge conditioner (calibrated to
    flapper-point metres, like the simulator's strain gauge), AI2 the amplifier's voltage
    monitor. Each AI channel: volts = offset + gain × value.
    """

    # Section 4.2/4.3: "voltage amplifier with a gain of 20".
    amp_gain: float = thesis.AMP_GAIN
    # ILD2300-2: 2 mm range on a 0-10 V output (5 V/mm), flapper zero at mid-range.
    laser_gain_v_per_m: float = 10.0 / 2e-3
    laser_offset_v: float = 5.0
    # SG75 set so 10 V spans the APA60SM's 82 um free stroke (Table 6), at the flapper point.
    strain_gauge_gain_v_per_m: float = 10.0 / thesis.APA_FREE_STROKE_M
    strain_gauge_offset_v: float = 0.0
    # Amplifier voltage monitor: piezo volts / amp_gain, so 150 V reads 7.5 V.
    monitor_gain: float = 1.0 / thesis.AMP_GAIN
    module_range_v: float = 10.0     # NI 9264 / NI 9239: ±10 V

    def problems(self):
        """Return the reasons this scaling is unusable (empty when fine)."""
        out = []
        for name in ('amp_gain', 'laser_gain_v_per_m', 'strain_gauge_gain_v_per_m',
                     'monitor_gain', 'module_range_v'):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                out.append(f'{name} must be a positive finite number')
        for name in ('laser_offset_v', 'strain_gauge_offset_v'):
            if not math.isfinite(getattr(self, name)):
                out.append(f'{name} must be finite')
        return out

    def clip(self, volts):
        """Clip to the ±10 V module range, as the modules do."""
        r = self.module_range_v
        return min(max(volts, -r), r)

    def ao_from_piezo(self, v_piezo):
        return self.clip(v_piezo / self.amp_gain)

    def piezo_from_ao(self, ao):
        return ao * self.amp_gain

    def ai_from_signals(self, laser_m, strain_gauge_m, v_piezo):
        """AI volts (AI_CHANNELS order) for the given physical values, clipped to ±10 V."""
        return (self.clip(self.laser_offset_v + self.laser_gain_v_per_m * laser_m),
                self.clip(self.strain_gauge_offset_v + self.strain_gauge_gain_v_per_m
                          * strain_gauge_m),
                self.clip(self.monitor_gain * v_piezo))

    def signals_from_ai(self, ai):
        """(laser m, strain gauge m, piezo V) from AI volts in AI_CHANNELS order."""
        return ((ai[0] - self.laser_offset_v) / self.laser_gain_v_per_m,
                (ai[1] - self.strain_gauge_offset_v) / self.strain_gauge_gain_v_per_m,
                ai[2] / self.monitor_gain)


def scaling_from(values):
    """Return the Scaling of the bridge's parameter values (a dict by parameter name)."""
    return Scaling(amp_gain=values['amp_gain'], laser_gain_v_per_m=values['laser_gain_v_per_m'],
                   laser_offset_v=values['laser_offset_v'],
                   strain_gauge_gain_v_per_m=values['strain_gauge_gain_v_per_m'],
                   strain_gauge_offset_v=values['strain_gauge_offset_v'],
                   monitor_gain=values['monitor_gain'])
