"""ROS 2 in and out, without a ROS installation (the ``ros`` extra: ``rosbags``).

* :mod:`~swarmcal.ros.topics`: TOPICS.toml, the map from a bag's topics to each robot's odometry,
  detections, ground truth and point sensors (tags), and to the ranges between tags and landmarks;
* :mod:`~swarmcal.ros.bag`: a bag read into a MR.CLAM log (2D) or a swarmcal dataset (3D), and its
  ranges into one table;
* :mod:`~swarmcal.ros.solve`: the 2D bag through the MR.CLAM model;
* :mod:`~swarmcal.ros.convert`: ``swarmcal convert``: MR.CLAM logs and datasets as bags;
* :mod:`~swarmcal.ros.write`: ``EST/estimate.mcap`` and ``EST/<id>.tum``;
* :mod:`~swarmcal.ros.rerun`: a Rerun recording (the ``viz`` extra: ``rerun-sdk``);
* :mod:`~swarmcal.ros.rmw`: rmw_zenoh's wire format (Humble and Jazzy): keys, attachments, liveliness
  tokens, QoS, GIDs;
* :mod:`~swarmcal.ros.live`: live ROS 2 topics on a Zenoh session in that format: publishers,
  subscribers, the graph (``zenoh`` extra);
* :mod:`~swarmcal.ros.play`: ``swarmcal play``: a bag's topics published live with its timing.

``docs/ros2.md`` is the user's guide. Only ``topics``, ``write``, ``rmw``, ``live`` and ``play`` import without rosbags.
"""

from swarmcal.ros.topics import TopicMap, TopicsError, parse_topics, read_topics
from swarmcal.ros.write import (Trajectories, estimate_trajectories, planar_trajectories, rosbags_available,
                                write_ros_estimate)

__all__ = ["TopicMap", "TopicsError", "Trajectories", "estimate_trajectories", "parse_topics",
           "planar_trajectories", "read_topics", "rosbags_available", "write_ros_estimate"]
