# Default deployment on one machine: every service meets at the router on Zenoh's usual port.
root: covgs
zenoh:
  connect: [tcp/127.0.0.1:7447]
  no_multicast_scouting: true
services:
  router:
    command: covgs router --listen tcp/127.0.0.1:7447 --no-multicast-scouting
    restart: on-failure
    max_restarts: 3
