"""ROS 2 over rmw_zenoh, spoken natively: the wire format (``wire``: CDR through rosbags,
type hashes, QoS, attachments), the conversions between ROS 2 messages and vservo's
(``convert``), and a node that joins a ROS 2 graph through a ``Bus`` (``node``)."""
