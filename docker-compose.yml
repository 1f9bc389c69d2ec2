# A small cluster on one host: PostgreSQL, one coordinator, three workers. Datasets go in
# ./data (mounted at /data in every container; submit paths under /data).
#   LA3D_ADMIN_TOKEN=... LA3D_WORKER_TOKEN=... docker compose up --build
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
    command: ["serve", "--listen", "0.0.0.0:8080", "--probe-listen", "127.0.0.1:8081", "--data-root", "/data"]
    environment:
      LA3D_DB: postgres://la3d:la3d@postgres:5432/la3d
      LA3D_ADMIN_TOKEN: ${LA3D_ADMIN_TOKEN:?set LA3D_ADMIN_TOKEN}
      LA3D_WORKER_TOKEN: ${LA3D_WORKER_TOKEN:?set LA3D_WORKER_TOKEN}
      LA3D_LEASE_SECONDS: "30"
    ports:
      - "8080:8080"
    volumes:
      - ./data:/data:ro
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

volumes:
  pgdata:
