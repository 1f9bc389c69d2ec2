# The compose cluster with its datasets in a bucket instead of a shared folder: an S3
# server (MinIO), a bucket made at start, and the coordinator and workers reading from it
# (no ./data mount anywhere). Laid over the main file, which it changes (a compose
# profile can only add services, so the coordinator's data root could not change):
#   LA3D_ADMIN_TOKEN=... LA3D_WORKER_TOKEN=... LA3D_S3_SECRET=... \
#     docker compose -f docker-compose.yml -f deploy/compose.s3.yml up --build
# Put a dataset in with any S3 client (`mc cp -r`, `aws s3 cp --recursive`) under
# s3://la3d-datasets/, and submit its URLs: {"coco": "s3://la3d-datasets/val/instances.json",
# "images": "s3://la3d-datasets/val/images", "artifacts": "s3://la3d-datasets/val/artifacts"}.
services:
  s3:
    image: minio/minio:latest
    command: ["server", "/objects", "--address", ":9000"]
    environment:
      MINIO_ROOT_USER: la3d
      MINIO_ROOT_PASSWORD: ${LA3D_S3_SECRET:?set LA3D_S3_SECRET (8 characters or more)}
    volumes:
      - objects:/objects
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 2s
      retries: 30

  s3-bucket:
    image: minio/mc:latest
    depends_on:
      s3:
        condition: service_healthy
    entrypoint: ["sh", "-c", "mc alias set s3 http://s3:9000 la3d \"$$LA3D_S3_SECRET\" && mc mb --ignore-existing s3/la3d-datasets"]
    environment:
      LA3D_S3_SECRET: ${LA3D_S3_SECRET:?set LA3D_S3_SECRET}

  coordinator:
    command: ["serve", "--listen", "0.0.0.0:8080", "--probe-listen", "127.0.0.1:8081", "--data-root", "s3://la3d-datasets"]
    environment: &object-store
      AWS_ENDPOINT: http://s3:9000
      AWS_ALLOW_HTTP: "true"
      AWS_REGION: us-east-1
      AWS_ACCESS_KEY_ID: la3d
      AWS_SECRET_ACCESS_KEY: ${LA3D_S3_SECRET:?set LA3D_S3_SECRET}
    volumes: !reset []
    depends_on:
      s3-bucket:
        condition: service_completed_successfully

  worker:
    # Each worker keeps what it fetched in a bounded cache of its own.
    command: ["work", "--slots", "2", "--kinds", "scene,object", "--object-cache-dir", "/cache", "--object-cache-mib", "2048"]
    environment: *object-store
    volumes: !override
      - type: tmpfs
        target: /cache
        tmpfs:
          size: 2281701376

volumes:
  objects:
