"""A recorder slower than the lockstep loop loses nothing: the runner holds the plant.

The loop's publishers keep the last 10,000 messages (LOCKSTEP_QOS); a listener further
behind than that lost messages, and once one had fallen that far behind Fast DDS gave
it nothing more (a 0.05 Hz campaign run recorded 30 of its 100 s). The runner now holds
the plant whenever the recorder or its own collector fall PACE_HIGH_STEPS behind.
"""

from piezo_flapper_ros.bag import recorder as bag_recorder
from piezo_flapper_ros.runner import experiment, lockstep
from piezo_flapper_ros.runner import scenario as scn

RATE = 10000.0
STEPS = 1500

SCENARIO = f"""
name: paced
reproduces: none (a slow recorder)
description: a PI + compensator sine, recorded by a recorder slower than the loop
control_rate_hz: {RATE}
nodes:
  reference_generator: {{kind: sine, amplitude: 7.5e-6, offset: 7.5e-6, frequency_hz: 20.0,
                        cycles: 3}}
  pi_controller: {{mode: pi_feedforward}}
  plant_simulator: {{diagnostics_period_s: 0.005}}
analysis: {{kind: cycles}}
checks: []
"""


def _slow_down(monkeypatch):
    import time
    make = bag_recorder.BagRecorder._callback

    def slow(self, name, conn):
        on_message = make(self, name, conn)

        def late(raw, info):
            # 5 ms a step, at most 200 steps/s: a tenth of the composed loop's pace here
            # (~2,000 steps/s, docs/bags.md), so even a loop slowed severalfold by a busy
            # host leaves it behind (it passed in both busy-core soaks of 9d80c5d).
            if name.endswith('/measurement'):
                time.sleep(5e-3)
            on_message(raw, info)
        return late
    monkeypatch.setattr(bag_recorder.BagRecorder, '_callback', slow)
    # Small thresholds, so a short run is held several times.
    monkeypatch.setattr(lockstep, 'PACE_HIGH_STEPS', 300)
    monkeypatch.setattr(lockstep, 'PACE_LOW_STEPS', 30)


def test_slow_recorder_holds_the_plant_and_the_bag_has_every_step(tmp_path, monkeypatch):
    path = tmp_path / 'paced.yaml'
    path.write_text(SCENARIO)
    sc = scn.load(str(path))
    free = experiment.run(sc, str(tmp_path / 'free'))
    _slow_down(monkeypatch)
    report = experiment.run(sc, str(tmp_path / 'paced'))
    topics = report['bag']['topics']
    # Every step of the run is in the bag, on each of the loop's topics.
    assert report['steps'] == STEPS
    assert topics['/measurement'] == STEPS + 1
    assert topics['/drive'] == STEPS + 1
    assert topics['/reference'] >= STEPS + 1
    # The runner held the plant (running false) and let it go again, each time, and the
    # plant did hold: a plant stepping on while `running` is false would leave the
    # recorder behind until the run's end, one hold in all; held, the recorder falls
    # 300 steps behind about every 270 steps. (The plant's diagnostics, the runner's view
    # of its progress, come every 50 steps here.)
    holds = [c for c in report['parameter_changes']
             if c['node'].endswith('plant_simulator') and c['name'] == 'running']
    assert sum(1 for c in holds if c['value'] is False) >= 2
    assert holds[-1]['value'] is True
    # A lockstep hold changes no result: the figures are the unheld run's, to the bit.
    assert report['hysteresis_percent'] == free['hysteresis_percent']
    assert report['rms_tracking_error_m'] == free['rms_tracking_error_m']
