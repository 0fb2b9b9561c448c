# One image for the API (`stbn serve --broker ...`) and the workers (`stbn worker ...`).
# Build from the repository root: docker build -f docker/Dockerfile -t stbn .
FROM python:3.12-slim
# PoCL (the CPU OpenCL driver) comes as a wheel; OpenCL needs only the ICD loader here.
RUN apt-get update && apt-get install -y --no-install-recommends ocl-icd-libopencl1 \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY pyproject.toml README.md LICENSE ./
COPY src src
COPY kernels kernels
COPY service service
COPY client client
RUN pip install --no-cache-dir ".[celery]" && rm -rf /src
RUN useradd --create-home --uid 1000 stbn && mkdir /cache && chown stbn /cache
USER stbn
WORKDIR /home/stbn
VOLUME /cache
EXPOSE 8000
ENTRYPOINT ["stbn"]
CMD ["--help"]
