# A small cluster on one host: PostgreSQL, one coordinator, three workers. Datasets go in
# ./data (mounted at /data in every container; submit paths under /data).
#   LA3D_ADMIN_TOKEN=... LA3D_WORKER_TOKEN=... docker compose up --build
# With the `gpu` profile, la3d's model servers (deploy/models) run beside them on the host's
# GPUs, their weights in ./weights (LA3D_WEIGHTS), and two workers whose every stage they
# serve: submissions that name the models `served` are labelled by the method end to end.
#   LA3D_ADMIN_TOKEN=... LA3D_WORKER_TOKEN=... docker compose --profile gpu up --build
services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: la3d
      POSTGRES_PASSWORD: la3d
      POSTGRES_DB: la3d
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "la3d"]
      interval: 2s
      retries: 30

  coordinator:
    build:
      context: .
      dockerfile: deploy/Dockerfile
    image: la3d:latest
    # Probes on a listener of their own: answered even when clients hold every connection.
    command: ["serve", "--listen", "0.0.0.0:8080", "--probe-listen", "127.0.0.1:8081", "--data-root", "/data",
              "--models", "served=/etc/la3d/served.toml"]
    environment:
      LA3D_DB: postgres://la3d:la3d@postgres:5432/la3d
      LA3D_ADMIN_TOKEN: ${LA3D_ADMIN_TOKEN:?set LA3D_ADMIN_TOKEN}
      LA3D_WORKER_TOKEN: ${LA3D_WORKER_TOKEN:?set LA3D_WORKER_TOKEN}
      LA3D_LEASE_SECONDS: "30"
    ports:
      - "8080:8080"
    volumes:
      - ./data:/data:ro
      - ./deploy/models/compose:/etc/la3d:ro
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      # Ready only while the store answers (`--version` could never fail).
      test: ["CMD", "la3d", "probe", "http://127.0.0.1:8081/readyz"]
      interval: 5s
      retries: 6

  worker:
    image: la3d:latest
    command: ["work", "--slots", "2", "--kinds", "scene,object"]
    environment:
      LA3D_COORDINATOR: http://coordinator:8080
      LA3D_WORKER_TOKEN: ${LA3D_WORKER_TOKEN:?set LA3D_WORKER_TOKEN}
      LA3D_GRACE_SECONDS: "30"
    volumes:
      - ./data:/data:ro
    depends_on:
      - coordinator
    # Longer than the drain, so SIGTERM lets running jobs finish or hand them back.
    stop_grace_period: 40s
    deploy:
      replicas: 3

  # The model servers, one process for every capability (deploy/models/compose/servers.toml).
  models:
    profiles: ["gpu"]
    build:
      context: .
      dockerfile: deploy/models/Dockerfile
    image: la3d-models:latest
    command: ["--config", "/etc/la3d/servers.toml"]
    volumes:
      - ${LA3D_WEIGHTS:-./weights}:/weights:ro
      - ./deploy/models/compose:/etc/la3d:ro
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: all
              capabilities: [gpu]
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8080/v2/health/ready')"]
      interval: 10s
      # Loading every model from disk takes minutes.
      start_period: 600s
      retries: 6

  worker-gpu:
    profiles: ["gpu"]
    image: la3d:latest
    command: ["work", "--slots", "4", "--kinds", "scene,object", "--models", "served=/etc/la3d/served.toml"]
    environment:
      LA3D_COORDINATOR: http://coordinator:8080
      LA3D_WORKER_TOKEN: ${LA3D_WORKER_TOKEN:?set LA3D_WORKER_TOKEN}
      LA3D_GRACE_SECONDS: "30"
    volumes:
      - ./data:/data:ro
      - ./deploy/models/compose:/etc/la3d:ro
    depends_on:
      coordinator:
        condition: service_started
      models:
        condition: service_healthy
    stop_grace_period: 40s
    deploy:
      replicas: 2

volumes:
  pgdata:
