# PIKE server and AIKE agents: one image, two console scripts (pike, aike).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
WORKDIR /app
COPY pyproject.toml README.md ./
COPY shared ./shared
COPY pike_server ./pike_server
COPY aike_agent ./aike_agent
COPY migrations ./migrations
# editable, so the server finds migrations/ beside its package
RUN pip install -e . && useradd --create-home pike && mkdir -p /data && chown pike /data
USER pike
ENV PIKE_DATA_DIR=/data AIKE_STATE_DIR=/home/pike/.aike
EXPOSE 8000
CMD ["pike", "serve", "--host", "0.0.0.0", "--port", "8000"]
