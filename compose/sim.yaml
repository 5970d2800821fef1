# The default deployment on one machine (`covgs up`): every service meets at the router on
# Zenoh's usual port, so any Zenoh client that connects to tcp/127.0.0.1:7447 sees every stream.
#
#   router      the meeting point
#   sim         PyBullet scene, realtime clock: images, joint states, ground truth
#   trainer     REST job API on http://127.0.0.1:8765 (CoVGS-IL training)
#   perception  the newest model of the task from the trainer; switches when a job succeeds
#   controller  UVS on perception's errors; holds until perception publishes
#
# For errors from the sim's ground truth instead of learned perception, see compose/uvs.yaml.
root: covgs
zenoh:
  connect: [tcp/127.0.0.1:7447]
  no_multicast_scouting: true
services:
  router:
    command: covgs router --listen tcp/127.0.0.1:7447 --no-multicast-scouting
    restart: on-failure
    max_restarts: 3
  sim:
    command: covgs sim --clock realtime --camera-rate 10 --no-multicast-scouting
    depends_on: [router]
    restart: on-failure
    max_restarts: 5
    ready_timeout: 120
  trainer:
    command: covgs trainer --port 8765 --workers 1 --no-multicast-scouting
    depends_on: [router]
    restart: on-failure
    max_restarts: 5
  perception:
    command: covgs perception --trainer-url http://127.0.0.1:8765 --task hammering --no-multicast-scouting
    depends_on: [trainer, sim]
    restart: on-failure
    max_restarts: 5
  controller:
    command: covgs controller --errors perception --no-multicast-scouting
    depends_on: [perception]
    restart: on-failure
    max_restarts: 5
