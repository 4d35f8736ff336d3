"""Reading and writing rosbag2 files, and where the shipped files (config, bags) are."""
