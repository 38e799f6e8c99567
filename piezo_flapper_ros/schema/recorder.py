"""recorder's parameters: what it records and how, whose parameters it snapshots."""

from .params import Param
from .topics import (ANALYSIS, CLOCK, COMPENSATOR_ESTIMATE, DIAGNOSTICS, DRIVE, FEEDFORWARD,
                     MEASUREMENT, REFERENCE)

DEFAULT_TOPICS = (MEASUREMENT, REFERENCE, FEEDFORWARD, DRIVE, ANALYSIS, DIAGNOSTICS,
                  COMPENSATOR_ESTIMATE, CLOCK, '/parameter_events', '/rosout')
# rosbag2 storage plugins (bag/recorder.py's writers).
STORAGE_NAMES = ('mcap', 'sqlite3')
DEFAULT_CHUNK_BYTES = 64 * 1024
DEFAULT_DEPTH = 0               # 0: keep all (reliable topics are then lossless)

GRAPH_NODES = ('plant_simulator', 'reference_generator', 'bouc_wen_compensator',
               'pi_controller', 'hysteresis_analyzer')

SPECS = [
    Param('topics', list(DEFAULT_TOPICS), 'Topics to record; relative names resolve in this '
          "node's namespace", read_only=True),
    Param('output', '', "Bag directory to create ('': rosbag2_<date>-<time> in the working "
          'directory); an existing path is refused', read_only=True),
    Param('storage', 'mcap', 'rosbag2 storage plugin', choices=STORAGE_NAMES,
          read_only=True),
    Param('wait_for_topics_s', 10.0, 'How long to wait for every topic to appear', 's',
          min=0.0, max=3600.0, read_only=True),
    Param('chunk_bytes', DEFAULT_CHUNK_BYTES, 'MCAP: close and flush a chunk at this size '
          '(what a SIGKILL can lose at most)', 'bytes', min=1024, max=2**30, read_only=True),
    Param('flush_period_s', 0.5, 'Also flush this often (MCAP: close the chunk; sqlite3: '
          'commit); 0: by size only', 's', min=0.0, max=3600.0, read_only=True),
    Param('depth', DEFAULT_DEPTH, 'Subscription queue depth (0: keep all, lossless for '
          'reliable topics)', '', min=0, max=1000000, read_only=True),
    Param('snapshot', True, 'Store the parameters of snapshot_nodes in run_info at start',
          read_only=True),
    Param('snapshot_nodes', list(GRAPH_NODES), 'Nodes whose parameters are stored; relative '
          "names resolve in this node's namespace", read_only=True),
    Param('snapshot_timeout_s', 5.0, 'How long to wait for the nodes to answer, in all', 's',
          min=0.0, max=600.0, read_only=True),
    Param('run_info', '{}', 'JSON object stored as run_info (scenario, analysis settings)',
          read_only=True),
    Param('status_period_s', 0.5, 'Publish ~/status this often, wall time (0: never)', 's',
          min=0.0, max=3600.0, read_only=True),
]
