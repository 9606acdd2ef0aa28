# bridgecam image for the compose and k8s examples (not built or run in CI: no docker on the build machine).
#   docker build -f deploy/compose/Dockerfile -t bridgecam:0.1.0 .
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/bridgecam
COPY pyproject.toml README.md ./
COPY bridgecam ./bridgecam
COPY deploy ./deploy
RUN pip install --no-cache-dir . \
    && useradd --system --create-home --home-dir /var/lib/bridgecam bridgecam \
    && rerun analytics disable || true
USER bridgecam
WORKDIR /var/lib/bridgecam
ENTRYPOINT ["bridgecam"]
