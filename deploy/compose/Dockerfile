# One image per service, all from these same files: SERVICE names what deploy/install.py installs
# (capture, capture[synthetic], detect, compensate, store, view, or bridgecam for everything). The router runs
# from any image (its command comes with services/common, which every service installs).
#   docker build -f deploy/compose/Dockerfile --build-arg SERVICE=capture -t bridgecam-capture:0.2.0 .
#   docker build -f deploy/compose/Dockerfile --build-arg SERVICE=detect  -t bridgecam-detect:0.2.0 .
# (not built in CI: the development machines run no docker daemon; tests/test_deploy_configs.py checks that every
# path this file copies exists and that each SERVICE is a distribution deploy/install.py knows.)
FROM python:3.11-slim
ARG SERVICE=bridgecam
WORKDIR /opt/bridgecam
COPY schemas ./schemas
COPY services ./services
COPY sim ./sim
COPY app ./app
COPY deploy ./deploy
RUN python deploy/install.py "$SERVICE" --no-cache-dir \
    && rm -rf schemas services sim app \
    && useradd --system --create-home --home-dir /var/lib/bridgecam bridgecam
USER bridgecam
# the view image carries rerun: no analytics from a monitoring host (docs/deployment.md)
RUN if command -v rerun >/dev/null; then rerun analytics disable; fi
WORKDIR /var/lib/bridgecam
ENTRYPOINT ["bridgecam"]
