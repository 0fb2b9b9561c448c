# CPU image: PoCL from PyPI gives the OpenCL device, so no driver is needed.
FROM python:3.11-slim
WORKDIR /src
COPY . .
RUN pip install --no-cache-dir .
ENTRYPOINT ["stbn"]
CMD ["--help"]
