"""Message definitions that are not part of ROS's standard set, as text for rosbags' type registry.

Real bags carry these definitions in their connection records; registering them lets rosbags
decode (and our simulator write) them without the vendor packages installed.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from rosbags.interfaces.typing import Typesdict

# NovAtel SPAN INSPVAX as the UrbanNav recordings' driver publishes it (angles in degrees,
# velocities in m/s, heights in metres, standard deviations 1-sigma).
INSPVAX_MSG = """
std_msgs/Header header
uint32 ins_status
uint32 position_type
float64 latitude
float64 longitude
float64 altitude
float32 undulation
float64 north_velocity
float64 east_velocity
float64 up_velocity
float64 roll
float64 pitch
float64 azimuth
float32 latitude_std
float32 longitude_std
float32 altitude_std
float32 north_velocity_std
float32 east_velocity_std
float32 up_velocity_std
float32 roll_std
float32 pitch_std
float32 azimuth_std
uint32 extended_status
uint16 seconds_since_update
"""

LIVOX_CUSTOM_POINT_MSG = """
uint32 offset_time
float32 x
float32 y
float32 z
uint8 reflectivity
uint8 tag
uint8 line
"""

LIVOX_CUSTOM_MSG_TEMPLATE = """
std_msgs/Header header
uint64 timebase
uint32 point_num
uint8 lidar_id
uint8[3] rsvd
{pkg}/CustomPoint[] points
"""

INSPVAX_TYPE = "novatel_msgs/msg/INSPVAX"
LIVOX_TYPES = ("livox_ros_driver2", "livox_ros_driver")


def custom_types() -> Typesdict:
    """All extra types, parsed, ready for ``Typestore.register``."""
    from rosbags.typesys import get_types_from_msg

    types: Typesdict = {}
    types.update(get_types_from_msg(INSPVAX_MSG, INSPVAX_TYPE))
    for pkg in LIVOX_TYPES:
        types.update(get_types_from_msg(LIVOX_CUSTOM_POINT_MSG, f"{pkg}/msg/CustomPoint"))
        types.update(get_types_from_msg(LIVOX_CUSTOM_MSG_TEMPLATE.format(pkg=pkg), f"{pkg}/msg/CustomMsg"))
    return types


def typestore(ros2: bool = False) -> Any:
    """A rosbags typestore with the standard ROS types plus ours."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    store.register(custom_types())
    return store
