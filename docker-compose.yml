# Written by `dvf compose --grid B`; edit the generator, not this file.
# Every process is a Zenoh client of the router service (access control holds only through it).
# Results, events and checkpoints land in the `runs` volume under /runs/B.

version: "3.8"

x-dvf: &dvf
  image: dvf:latest
  build:
    context: .
    args:
      BASE: python:3.11-slim
  init: true
  volumes:
    - runs:/runs
  environment:
    PYTHONUNBUFFERED: "1"
  healthcheck:
    test: ["CMD", "python", "-m", "dvf.health", "/tmp/dvf.health"]
    interval: 5s
    timeout: 5s
    retries: 3
    start_period: 60s

services:
  router:
    image: eclipse/zenoh:1.10.2
    init: true
    restart: unless-stopped
    ports:
      - "127.0.0.1:7447:7447"
    volumes:
      - ./configs/zenoh/router.json5:/cfg/router.json5:ro
    command: ["-c", "/cfg/router.json5"]
  orchestrator:
    <<: *dvf
    restart: on-failure
    depends_on:
      - router
    command: ["dvf", "orchestrator", "--grid", "B", "--algorithm", "dvf", "--learn-steps", "60000", "--eval-steps", "60000", "--run-id", "B-dvf-s0-t0", "--mode", "client", "--connect", "tcp/router:7447", "--connect-timeout", "60", "--checkpoint-dir", "/runs/B/checkpoints", "--checkpoint-every", "1000", "--health-file", "/tmp/dvf.health", "--out", "/runs/B"]
  plant:
    <<: *dvf
    restart: on-failure
    depends_on:
      - router
    command: ["dvf", "plant", "--grid", "B", "--algorithm", "dvf", "--learn-steps", "60000", "--eval-steps", "60000", "--run-id", "B-dvf-s0-t0", "--mode", "client", "--connect", "tcp/router:7447", "--connect-timeout", "60", "--checkpoint-dir", "/runs/B/checkpoints", "--checkpoint-every", "1000", "--health-file", "/tmp/dvf.health"]
  node-d0:
    <<: *dvf
    restart: on-failure
    depends_on:
      - router
    command: ["dvf", "node", "--id", "D0", "--grid", "B", "--algorithm", "dvf", "--learn-steps", "60000", "--eval-steps", "60000", "--run-id", "B-dvf-s0-t0", "--mode", "client", "--connect", "tcp/router:7447", "--connect-timeout", "60", "--checkpoint-dir", "/runs/B/checkpoints", "--checkpoint-every", "1000", "--health-file", "/tmp/dvf.health"]
  node-d1:
    <<: *dvf
    restart: on-failure
    depends_on:
      - router
    command: ["dvf", "node", "--id", "D1", "--grid", "B", "--algorithm", "dvf", "--learn-steps", "60000", "--eval-steps", "60000", "--run-id", "B-dvf-s0-t0", "--mode", "client", "--connect", "tcp/router:7447", "--connect-timeout", "60", "--checkpoint-dir", "/runs/B/checkpoints", "--checkpoint-every", "1000", "--health-file", "/tmp/dvf.health"]
  node-d2:
    <<: *dvf
    restart: on-failure
    depends_on:
      - router
    command: ["dvf", "node", "--id", "D2", "--grid", "B", "--algorithm", "dvf", "--learn-steps", "60000", "--eval-steps", "60000", "--run-id", "B-dvf-s0-t0", "--mode", "client", "--connect", "tcp/router:7447", "--connect-timeout", "60", "--checkpoint-dir", "/runs/B/checkpoints", "--checkpoint-every", "1000", "--health-file", "/tmp/dvf.health"]
  node-d3:
    <<: *dvf
    restart: on-failure
    depends_on:
      - router
    command: ["dvf", "node", "--id", "D3", "--grid", "B", "--algorithm", "dvf", "--learn-steps", "60000", "--eval-steps", "60000", "--run-id", "B-dvf-s0-t0", "--mode", "client", "--connect", "tcp/router:7447", "--connect-timeout", "60", "--checkpoint-dir", "/runs/B/checkpoints", "--checkpoint-every", "1000", "--health-file", "/tmp/dvf.health"]

volumes:
  runs: {}
