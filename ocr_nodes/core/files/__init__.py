"""Files in and out: rosbag2 files, the shipped files (config, bags), headless figures."""
