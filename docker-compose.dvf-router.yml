# Written by `dvf compose --router-override`; edit the generator, not this file.
# The router from our own image (`dvf router`) instead of eclipse/zenoh:1.10.2, for hosts that reach no
# registry: docker-compose -f docker-compose.yml -f docker-compose.dvf-router.yml up

version: "3.8"

services:
  router:
    image: dvf:latest
    build:
      context: .
      args:
        BASE: python:3.11-slim
    command: ["dvf", "router", "--listen", "tcp/0.0.0.0:7447", "--health-file", "/tmp/dvf.health"]
    healthcheck:
      test: ["CMD", "python", "-m", "dvf.health", "/tmp/dvf.health"]
      interval: 5s
      timeout: 5s
      retries: 3
      start_period: 60s
