# impactometer beside a data-acquisition host. From the repository root:
#   docker compose -f docker/compose.yaml up --build
services:
  impactometer:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: impactometer:latest
    ports:
      - "8080:8080"
    environment:
      # Required by POST /v1/maps when set.
      IMPACTOMETER_API_KEY: ${IMPACTOMETER_API_KEY:-}
      IMPACTOMETER_BODY_LIMIT_BYTES: "33554432"
      IMPACTOMETER_REQUEST_TIMEOUT_S: "30"
    volumes:
      # Replace the baked-in maps with the lab's own (read-only).
      - ../maps:/opt/impactometer/maps:ro
    restart: unless-stopped
    stop_grace_period: 30s

  # The acquisition side: sends each recorded trace to the service as a lab script would.
  daq:
    image: python:3.11-slim
    depends_on:
      impactometer:
        condition: service_healthy
    volumes:
      - ../scripts:/scripts:ro
      - ../tests/fixtures:/traces:ro
    command: ["python", "/scripts/daq_client.py", "--url", "http://impactometer:8080", "/traces/trace-30kg-0.2m-150kPa.json"]
