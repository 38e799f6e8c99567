"""Recording runs as rosbag2 bags and analysing them offline (docs/bags.md).

- recorder: BagRecorder writes the raw CDR of a set of topics into a rosbag2 bag
  (MCAP or sqlite3) with rosbags, plus what the run was (/run_info, custom_data).
- reader: open_bag reads closed bags and bags whose recorder was killed.
- analysis: the offline report, with the online analyzer's pairing and metrics;
  settings: what it analyses and where each setting came from; pairing: samples made
  by stamp as the analyzer node makes them.
- plots: PNG figures of a report (matplotlib, Agg canvas).
"""
