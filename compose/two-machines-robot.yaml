# The same services split over two machines. This file runs on the ROBOT machine (the one wired
# to the arm and cameras, here the simulator stands in): the router listens on every interface
# so that the other machine can connect, and the sim and controller stay next to the arm.
# The other machine runs compose/two-machines-compute.yaml (trainer and perception).
#
#   robot-pc$    covgs up compose/two-machines-robot.yaml
#   compute-pc$  covgs up compose/two-machines-compute.yaml   (edit robot-pc's address first)
root: covgs
zenoh:
  connect: [tcp/127.0.0.1:7447]
  no_multicast_scouting: true
services:
  router:
    command: covgs router --listen tcp/0.0.0.0:7447 --no-multicast-scouting
    restart: on-failure
  sim:
    command: covgs sim --clock realtime --no-multicast-scouting
    depends_on: [router]
    restart: on-failure
    ready_timeout: 120
  controller:
    command: covgs controller --errors perception --no-multicast-scouting
    depends_on: [router]
    restart: on-failure
