# The image of every platoon service in compose.yaml: the package and its roles
# (python -m platoon.world | platoon.leader | platoon.agent | platoon.tools.recorder, and the
# `platoon` command).
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /app
COPY pyproject.toml README.md ./
COPY model ./model
COPY common ./common
COPY agent ./agent
COPY leader ./leader
COPY world ./world
COPY monitor ./monitor
COPY tools ./tools
RUN pip install . && python -c "import zenoh, platoon.world, platoon.leader, platoon.agent, platoon.tools.recorder"
# the agents' compiled tick (agent/kernel.py), compiled once into the image's numba cache
ENV NUMBA_CACHE_DIR=/app/numba-cache
RUN python -c "from platoon.agent.core import compile_all; compile_all()"

# A run folder is written under /runs (mount a volume there).
VOLUME ["/runs"]
CMD ["platoon", "--help"]
