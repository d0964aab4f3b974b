"""rosbag2 tools on the rosbags library: read and write, play, record, process, sample,
evaluate, inspect and benchmark."""
