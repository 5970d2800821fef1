# The COMPUTE machine of the two-machine deployment (see compose/two-machines-robot.yaml): no
# router of its own; every service connects to the robot machine's router. Replace robot-pc
# with its address. The trainer stays on loopback here; to reach it from elsewhere bind it with
# --host 0.0.0.0 --token SECRET (a token is required beyond loopback).
root: covgs
zenoh:
  connect: [tcp/robot-pc:7447]
  no_multicast_scouting: true
services:
  trainer:
    command: covgs trainer --port 8765 --connect tcp/robot-pc:7447 --no-multicast-scouting
    restart: on-failure
  perception:
    command: covgs perception --trainer-url http://127.0.0.1:8765 --connect tcp/robot-pc:7447 --no-multicast-scouting
    depends_on: [trainer]
    restart: on-failure
