"""Bytes in and out: recordings (MCAP, ROS 1 and ROS 2 bags) and their damage-tolerant readers, image
decoding, the MCAP writer, annotation building, writing files atomically, and the output format
(topic names, sources, the hypotheses record)."""
