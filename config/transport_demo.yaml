# The two-process transport demo: a router, a talker publishing action chunks at 10 Hz,
# and a listener logging rate and one-way latency.
robot_id: r1
zenoh:
  mode: client
  connect: ["tcp/127.0.0.1:7447"]
router:
  listen: ["tcp/127.0.0.1:7447"]
services:
  demo_talker:
    params: {rate_hz: 10}
  demo_listener: {}
