# ultraslow on Docker Compose: simulator, controller, teacher data collection, trainer, router.
#
#   docker compose -f docker/compose.yaml up --build sim controller    # one 60 s realtime run; returns when both end
#   docker compose -f docker/compose.yaml run --rm controller ultraslow report /runs/compose
#   docker compose -f docker/compose.yaml --profile train up collect trainer   # teacher data, then training
#   docker compose -f docker/compose.yaml --profile can up sim-can controller-can   # real can0
#
# Zenoh topology: the simulator listens on its container's port 7447 (peer mode) and the
# controller connects to it (ZENOH_PEER, default sim). The router (profile router) is for more
# hosts: it connects to the simulator and listens on the host's port 7447; set
# ZENOH_PEER=zenoh-router to send the controller through it (`--zenoh-mode client` against the
# router also works). docs/deployment.md has the two-host and CAN set-ups. Run folders live in
# the named volume `runs` (truth.mcap from the simulator, run.mcap from the controller).
#
# Images: `docker build` needs the internet (Debian packages and PyPI) unless it is given a
# wheel folder: docker/fetch-wheels.sh fills one, and
#   docker build -f docker/Dockerfile --build-arg OFFLINE=1 --build-context wheels=docker/wheels \
#       --target runtime -t ultraslow:runtime .
# builds with no network (the base image python:3.11-slim must already be on the host).
#
# tests/test_docker.py parses this file and runs every service's command line outside a container.

name: ultraslow

x-runtime: &runtime
  image: ultraslow:runtime
  build:
    context: ..
    dockerfile: docker/Dockerfile
    target: runtime
  environment: &env
    OPENBLAS_NUM_THREADS: "1"
    OMP_NUM_THREADS: "1"
    MKL_NUM_THREADS: "1"
    PYTHONUNBUFFERED: "1"
  stop_signal: SIGINT      # the processes close their MCAP logs on SIGINT/SIGTERM
  stop_grace_period: 20s
  restart: "no"
  # SCHED_FIFO for the Zenoh I/O threads (--io-priority, default 10): states and commands move
  # at once instead of when a busy control loop's time slice ends. Without these the processes
  # run anyway and their summaries say the priority was refused.
  cap_add: [SYS_NICE]
  ulimits:
    rtprio: 99

x-cluster: &cluster
  image: ultraslow:cluster
  build:
    context: ..
    dockerfile: docker/Dockerfile
    target: cluster
  profiles: [cluster]
  network_mode: host
  environment:
    <<: *env
    RAY_AUTH_MODE: token
    RAY_AUTH_TOKEN: ${RAY_AUTH_TOKEN:-}
    RAY_worker_niceness: "0"   # Ray's default 15 starves the runs' processes behind other load
  restart: unless-stopped

services:
  zenoh-router:
    image: eclipse/zenoh:1.10.2        # same Zenoh release as eclipse-zenoh in constraints.txt
    profiles: [router]                 # not part of `up sim controller`: a router never exits
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./zenoh-router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "7447:7447/tcp"
    environment:
      RUST_LOG: info
    networks: [go2net]
    restart: "no"

  sim:
    <<: *runtime
    command:
      - ultraslow
      - sim
      - --scenario
      - flat
      - --clock
      - realtime
      - --duration
      - "60"
      - --endpoint
      - tcp/0.0.0.0:7447
      - --prefix
      - go2
      - --connect-timeout
      - "300"
      - --out
      - /runs/compose
    volumes:
      - runs:/runs
    networks: [go2net]

  controller:
    <<: *runtime
    command:
      - ultraslow
      - controller
      - --scenario
      - flat
      - --policy
      - stand
      - --duration
      - "60"
      - --endpoint
      - tcp/${ZENOH_PEER:-sim}:7447
      - --prefix
      - go2
      - --connect-timeout
      - "300"
      - --out
      - /runs/compose
    volumes:
      - runs:/runs
    networks: [go2net]
    depends_on: [sim]

  # Teacher data for the trainer: a lockstep VBL-QP run on one diagonal (both processes in this
  # container, on its loopback), 180 s of two-leg samples into /runs/collect-lfrh/run.mcap.
  collect:
    <<: *runtime
    profiles: [train]
    command:
      - ultraslow
      - collect
      - --pair
      - lfrh
      - --duration
      - "180"
      - --out
      - /runs/collect-lfrh
    volumes:
      - runs:/runs
    network_mode: none

  trainer:
    image: ultraslow:trainer
    build:
      context: ..
      dockerfile: docker/Dockerfile
      target: trainer
    profiles: [train]
    command:
      - ultraslow
      - train
      - /runs/collect-lfrh
      - --pair
      - lfrh
      - --out
      - /models/lfrh
    environment: *env
    volumes:
      - runs:/runs:ro
      - models:/models
    network_mode: none         # offline: logs in, weights and certificate out
    restart: "no"
    depends_on:
      collect:
        condition: service_completed_successfully

  # CAN variant: motor frames on a real SocketCAN bus (bring it up on each host first:
  # `ip link set can0 up type can bitrate 1000000`). SocketCAN interfaces belong to a network
  # namespace, so these share the host's network; truth and footholds stay on Zenoh.
  # Two hosts wired to one bus: `up sim-can` on host A, `SIM_HOST=<A> ... up controller-can`
  # on host B. One host: CAN_CHANNEL=vcan0 (a real can0 alone has nobody to ACK frames).
  sim-can:
    <<: *runtime
    profiles: [can]
    network_mode: host
    command:
      - ultraslow
      - sim
      - --scenario
      - flat
      - --clock
      - realtime
      - --duration
      - "60"
      - --transport
      - can
      - --can-interface
      - socketcan
      - --can-channel
      - ${CAN_CHANNEL:-can0}
      - --endpoint
      - tcp/0.0.0.0:7447
      - --connect-timeout
      - "300"
      - --out
      - /runs/compose-can
    volumes:
      - runs:/runs

  controller-can:
    <<: *runtime
    profiles: [can]
    network_mode: host
    command:
      - ultraslow
      - controller
      - --scenario
      - flat
      - --policy
      - stand
      - --duration
      - "60"
      - --transport
      - can
      - --can-interface
      - socketcan
      - --can-channel
      - ${CAN_CHANNEL:-can0}
      - --endpoint
      - tcp/${SIM_HOST:-127.0.0.1}:7447
      - --connect-timeout
      - "300"
      - --out
      - /runs/compose-can
    volumes:
      - runs:/runs

  # Campaigns across hosts (profile cluster): a Ray head on one host, a Ray worker on each host,
  # the campaign (any sweep, --engine ray) started from the head's host. Ray uses many ports
  # between hosts, so these share the host's network. The same RAY_AUTH_TOKEN on every host
  # (e.g. `openssl rand -hex 32`); RAY_CPUS: runs at a time on that host (each run is two processes).
  #   host A:  RAY_AUTH_TOKEN=... docker compose -f docker/compose.yaml --profile cluster up -d ray-head
  #   host B:  RAY_AUTH_TOKEN=... RAY_HEAD=<A> docker compose -f docker/compose.yaml --profile cluster up -d ray-worker
  #   host A:  RAY_AUTH_TOKEN=... docker compose -f docker/compose.yaml --profile cluster run --rm campaign
  #            (the default sweep-gait; give another command line after `campaign` for another campaign)
  # Each run's folder is packed on the worker and unpacked into the campaign's --out on host A.
  ray-head:
    <<: *cluster
    command:
      - ray
      - start
      - --head
      - --block
      - --port=6379
      - --num-cpus=${RAY_CPUS:-2}
      - --include-dashboard=false
      - --disable-usage-stats

  ray-worker:
    <<: *cluster
    command:
      - ray
      - start
      - --block
      - --address=${RAY_HEAD:-127.0.0.1}:6379
      - --num-cpus=${RAY_CPUS:-2}
      - --disable-usage-stats

  campaign:
    <<: *cluster
    restart: "no"
    volumes:
      - runs:/runs
    command:
      - ultraslow
      - sweep-gait
      - --engine
      - ray
      - --address
      - ${RAY_HEAD:-127.0.0.1}:6379
      - --out
      - /runs/sweep-gait

volumes:
  runs:
  models:

networks:
  go2net:
    driver: bridge
