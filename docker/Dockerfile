# swarmslam services image: one image, one service per container (see docker/compose.yaml).
FROM python:3.11-slim
ENV PYTHONUNBUFFERED=1 OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
WORKDIR /opt/swarmslam
COPY pyproject.toml README.md ./
COPY common ./common
COPY services ./services
RUN pip install --no-cache-dir . && useradd --create-home swarmslam
USER swarmslam
WORKDIR /home/swarmslam
ENTRYPOINT ["swarmslam"]
CMD ["--help"]
