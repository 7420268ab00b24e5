"""QoS of the learner's topics (kept apart from ``messages`` so the two can change alone)."""
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

# Learner announcements (policy_update, collect): latched, the latest reaches late joiners.
UPDATE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                        reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL)
# The learner's (and recorder's) subscriptions: compatible with the reliable publishers of
# observation, action and episode_end, with a reader queue deep enough that a learner busy
# for seconds loses nothing (samples wait in DDS, not in Python).
INGEST_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10000,
                        reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)
