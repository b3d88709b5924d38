"""rmw_zenoh's wire format (swarmcal.ros.rmw) against rmw_zenoh's released sources, for Humble
and Jazzy: key expressions, liveliness tokens (written and parsed), the compact QoS, the
attachment and the GID.

Origin of every quoted string: the imports of ros2/rmw_zenoh's release branches in the
ros2-gbp/rmw_zenoh-release repository, tags ``upstream/0.2.10`` (Jazzy, rmw_zenoh_cpp 0.2.10) and
``upstream/0.1.9`` (Humble, rmw_zenoh_cpp 0.1.9); the file is named at each quote.
"""

from __future__ import annotations

import struct

import pytest

pytest.importorskip("rosbags", reason="needs the ros extra (rosbags)")
pytest.importorskip("xxhash", reason="needs the ros extra (xxhash)")

from swarmcal.ros import rmw  # noqa: E402

STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
ADD_TWO_INTS_HASH = "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a"

# upstream/0.2.10 (Jazzy) docs/design.md, "Topic and Service name mapping to Zenoh key expressions":
JAZZY_CHATTER_KEY = "0/chatter/std_msgs::msg::dds_::String_/" + STRING_HASH
JAZZY_ROBOT1_CHATTER_KEY = "0/robot1/chatter/std_msgs::msg::dds_::String_/" + STRING_HASH
# upstream/0.2.10 docs/design.md, "Graph Cache" examples (demo_nodes_cpp):
JAZZY_LISTENER_NODE = "@ros2_lv/0/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
JAZZY_LISTENER_SUB = ("@ros2_lv/0/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/"
                      "std_msgs::msg::dds_::String_/" + STRING_HASH + "/::,10:,:,:,,")
JAZZY_TALKER_PUB = ("@ros2_lv/0/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
                    "std_msgs::msg::dds_::String_/" + STRING_HASH + "/::,7:,:,:,,")
JAZZY_SERVER = ("@ros2_lv/0/f9980ee0495eaafb3e38f0d19e2eae12/0/10/SS/%/%/add_two_ints_server/%add_two_ints/"
                "example_interfaces::srv::dds_::AddTwoInts_/" + ADD_TWO_INTS_HASH + "/::,10:,:,:,,")

# upstream/0.1.9 (Humble) docs/design.md gives the formats
#   `<domain_id>/<fully_qualified_name>/<type_name>/TypeHashNotSupported`
#   @ros2_lv/<domain_id>/<session_id>/<node_id>/<entity_id>/<entity_kind>/<mangled_enclave>/
#     <mangled_namespace>/<node_name>/<mangled_qualified_name>/<type_name>/TypeHashNotSupported/<qos>
# but its examples are Jazzy's, unchanged (with RIHS01 hashes); 0.1.9 src/detail/rmw_publisher_data.cpp
# and rmw_subscription_data.cpp set `const char * type_hash_c_str = "TypeHashNotSupported";` ("Humble
# doesn't support type hash, but we leave it in place as a constant"). The Humble keys below are the
# design examples written in the Humble format:
HUMBLE_CHATTER_KEY = "0/chatter/std_msgs::msg::dds_::String_/TypeHashNotSupported"
HUMBLE_TALKER_PUB = JAZZY_TALKER_PUB.replace(STRING_HASH, "TypeHashNotSupported")
HUMBLE_LISTENER_SUB = JAZZY_LISTENER_SUB.replace(STRING_HASH, "TypeHashNotSupported")

# GIDs: rmw_zenoh's own hash (0.1.9 and 0.2.10 src/detail/simplified_xxhash3.cpp, identical in both,
# with Entity::Entity's `memcpy` of low64 then high64 from liveliness_utils.cpp) compiled and run on
# the tokens above (x86-64, 2026-12-25); the sources give no example GID.
REFERENCE_GIDS = {
    JAZZY_LISTENER_NODE: "5bd72f4daf53c0bb00c7394e7fc19547",
    JAZZY_TALKER_PUB: "eb85fa883b7846dc448a4501890ad062",
    HUMBLE_TALKER_PUB: "e857e03457b3c9edd3639c29337e669a",
}


def test_type_hash_per_distro():
    assert rmw.type_hash("std_msgs/msg/String", "jazzy") == STRING_HASH
    assert rmw.type_hash("std_msgs/msg/String") == STRING_HASH   # Jazzy is the default
    assert rmw.type_hash("std_msgs/msg/String", "humble") == "TypeHashNotSupported"
    with pytest.raises(ValueError, match="iron"):
        rmw.type_hash("std_msgs/msg/String", "iron")


@pytest.mark.parametrize("distro, chatter, robot1", [
    ("jazzy", JAZZY_CHATTER_KEY, JAZZY_ROBOT1_CHATTER_KEY),
    ("humble", HUMBLE_CHATTER_KEY, HUMBLE_CHATTER_KEY.replace("0/chatter", "0/robot1/chatter")),
])
def test_topic_keyexprs_match_the_design_document(distro, chatter, robot1):
    h = rmw.type_hash("std_msgs/msg/String", distro)
    assert rmw.topic_keyexpr("/chatter", "std_msgs/msg/String", h) == chatter
    assert rmw.topic_keyexpr("/robot1/chatter", "std_msgs/msg/String", h) == robot1
    assert rmw.dds_type("std_msgs/msg/String") == "std_msgs::msg::dds_::String_"
    assert rmw.ros_type("std_msgs::msg::dds_::String_") == "std_msgs/msg/String"
    # the subscriber's pattern has a wildcard for the hash, so Humble's and Jazzy's keys both match it
    assert rmw.topic_pattern("/chatter", "std_msgs/msg/String") == "0/chatter/std_msgs::msg::dds_::String_/*"


@pytest.mark.parametrize("distro, talker, listener", [
    ("jazzy", JAZZY_TALKER_PUB, JAZZY_LISTENER_SUB), ("humble", HUMBLE_TALKER_PUB, HUMBLE_LISTENER_SUB)])
def test_liveliness_tokens_are_written_as_the_design_document(distro, talker, listener):
    node = rmw.Entity("aac3178e146ba6f1fc6e6a4085e77f21", 0, 0, "NN", "listener")
    assert node.token() == JAZZY_LISTENER_NODE                      # a node's token is the same in both
    assert rmw.Entity.endpoint(node, 10, "MS", "/chatter", "std_msgs/msg/String", distro,
                               rmw.QoS(depth=10)).token() == listener
    talker_node = rmw.Entity("8b20917502ee955ac4476e0266340d5c", 0, 0, "NN", "talker")
    assert rmw.Entity.endpoint(talker_node, 10, "MP", "/chatter", "std_msgs/msg/String", distro,
                               rmw.QoS(depth=7)).token() == talker


@pytest.mark.parametrize("token", [JAZZY_LISTENER_NODE, JAZZY_LISTENER_SUB, JAZZY_TALKER_PUB, JAZZY_SERVER,
                                   HUMBLE_TALKER_PUB, HUMBLE_LISTENER_SUB])
def test_liveliness_tokens_parse_and_write_back(token):
    e = rmw.Entity.parse(token)
    assert e.token() == token
    assert e.domain == 0 and e.namespace == "/" and e.enclave == "/"


def test_parsed_publisher_token_fields():
    e = rmw.Entity.parse(JAZZY_TALKER_PUB)
    assert (e.zid, e.node_id, e.entity_id, e.kind, e.node) == (
        "8b20917502ee955ac4476e0266340d5c", 0, 10, "MP", "talker")
    assert (e.topic, e.msgtype, e.type_hash) == ("/chatter", "std_msgs/msg/String", STRING_HASH)
    assert e.qos == rmw.QoS(depth=7) and not e.qos.transient_local
    h = rmw.Entity.parse(HUMBLE_TALKER_PUB)
    assert h.type_hash == "TypeHashNotSupported" and h.topic == "/chatter"
    n = rmw.Entity.parse("@ros2_lv/3/aac3178e146ba6f1fc6e6a4085e77f21/1/1/NN/%/%robot1/planner")
    assert (n.domain, n.node_id, n.kind, n.namespace, n.node, n.topic) == (3, 1, "NN", "/robot1", "planner", None)


@pytest.mark.parametrize("bad", [
    "@ros2_lv/0/zid/0/0/XX/%/%/listener",                         # unknown kind
    "@ros2_lv/0/zid/0/0/NN/%/%",                                  # too short
    "@ros2/0/zid/0/0/NN/%/%/listener",                            # not the admin space
    "@ros2_lv/0/zid/a/0/NN/%/%/listener",                         # node id not a number
    "@ros2_lv/0/zid/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/h",   # no QoS
    JAZZY_TALKER_PUB.replace("::,7:,:,:,,", "::,seven:,:,:,,"),   # QoS depth not a number
    JAZZY_TALKER_PUB.replace("::,7:,:,:,,", "::,7:,:,:,"),        # QoS missing a field
])
def test_malformed_tokens_are_refused(bad):
    with pytest.raises(ValueError):
        rmw.Entity.parse(bad)


def test_compact_qos_both_ways():
    # the design document's two QoS strings (upstream/0.2.10 docs/design.md) and rmw_zenoh's defaults
    # (qos.cpp: reliable, volatile, keep-last 42, infinite durations, automatic liveliness)
    assert rmw.QoS().keyexpr() == "::,:,:,:,,"
    assert rmw.QoS(depth=10).keyexpr() == "::,10:,:,:,,"
    assert rmw.QoS.parse("::,7:,:,:,,") == rmw.QoS(depth=7)
    latched = rmw.QoS(durability=rmw.TRANSIENT_LOCAL, depth=1)
    assert latched.keyexpr() == ":1:,1:,:,:,," and rmw.QoS.parse(":1:,1:,:,:,,") == latched
    odd = rmw.QoS(reliability=rmw.BEST_EFFORT, history=rmw.KEEP_ALL, deadline=(1, 500), lifespan=(2, 0),
                  lease=(3, 4))
    assert odd.keyexpr() == "2::2,:1,500:2,0:,3,4"
    assert rmw.QoS.parse(odd.keyexpr()) == odd


def test_gid_is_rmw_zenohs_xxh3_128_of_the_token():
    import xxhash

    for token, expected in REFERENCE_GIDS.items():
        assert rmw.gid(token).hex() == expected
        assert rmw.Entity.parse(token).gid.hex() == expected
        h = xxhash.xxh3_128_intdigest(token.encode())   # low 64 bits then high 64, each little-endian
        assert rmw.gid(token) == (h & (2**64 - 1)).to_bytes(8, "little") + (h >> 64).to_bytes(8, "little")


def test_attachment_layout():
    # upstream/0.2.10 and upstream/0.1.9 docs/design.md, "Publishers": "8 bytes for the sequence number
    # (int64_t), encoded as a little-endian; 8 bytes for the timestamp (number of ns since UNIX EPOCH as
    # int64_t), encoded as a little-endian; 1 byte for the length of the publisher GID (currently always
    # 16); 16 bytes for the publisher GID". attachment_helpers.cpp (both) writes it with zenoh-ext's
    # Serializer: int64, int64, std::array<uint8_t, 16>.
    gid = bytes.fromhex(REFERENCE_GIDS[JAZZY_TALKER_PUB])
    a = rmw.attachment(7, 1_700_000_000_123_456_789, gid)
    assert len(a) == 33 and a[16] == 16 and a[17:] == gid
    assert struct.unpack("<qq", a[:16]) == (7, 1_700_000_000_123_456_789)
    assert rmw.parse_attachment(a) == (7, 1_700_000_000_123_456_789, gid)
    with pytest.raises(ValueError):
        rmw.attachment(1, 2, b"short")
    for bad in (b"", a[:-1], a + b"\x00", a[:16] + b"\x0f" + a[17:]):
        with pytest.raises(ValueError):
            rmw.parse_attachment(bad)


def test_attachment_is_zenoh_ext_serialisation():
    """The same bytes as zenoh-ext's serialiser (zenoh-python's, the format of zenoh-cpp's
    zenoh::ext::Serializer that attachment_helpers.cpp uses) of (int64, int64, 16 bytes)."""
    ext = pytest.importorskip("zenoh.ext", reason="needs the zenoh extra")
    gid = bytes(range(16))
    raw = ext.z_serialize((ext.Int64(42), ext.Int64(-5), gid)).to_bytes()
    assert rmw.attachment(42, -5, gid) == raw
