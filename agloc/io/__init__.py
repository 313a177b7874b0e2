"""File formats: LAS/LAZ, ROS bags, message definitions, release text files."""
