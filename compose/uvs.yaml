# The simulator servoed by the UVS controller. The error source is chosen in two places that
# must agree: the `errors` service below (the oracle, from the sim's ground truth; or learned
# perception: `module: covgs_perception`, `args: [--model, M]`, `alive_as: perception`) and
# the controller's `--errors oracle|perception`.
#   covgs up compose/uvs.yaml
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
    command: covgs sim --clock realtime --no-multicast-scouting
    depends_on: [router]
    restart: on-failure
    ready_timeout: 120
  errors:
    module: covgs_controller.oracle
    args: [--no-multicast-scouting]
    alive_as: oracle
    depends_on: [sim]
    restart: on-failure
  controller:
    command: covgs controller --errors oracle --no-multicast-scouting
    depends_on: [errors]
    restart: on-failure
