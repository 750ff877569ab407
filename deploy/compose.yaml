# Plant simulator + controller on a private network; the dispatch OPC UA port is the
# only one published. `docker compose -f deploy/compose.yaml up` (add `--profile monitoring`
# for Prometheus with the alert rules and Grafana with the dashboard, both on 127.0.0.1 only:
# docs/observability.md). Config is mounted read-only from ../config; the historian and the PKI
# live in named volumes. The plant's station PLCs accept writes only from their allowed writers
# (reads are open): the controller has a fixed address on the pipeline network, the only one allowed.
name: oilpipe

services:
  plant:
    image: oilpipe:0.1.0   # built here from the Dockerfile: a local image has no registry digest
    build:
      context: ..
      dockerfile: Dockerfile
    # --allow-writer: the controller's fixed address below (the default, 127.0.0.1, is loopback only)
    command: ["plant", "--host", "0.0.0.0", "--port", "5020", "--scenario", "paper", "--time-scale", "1",
              "--allow-writer", "172.28.0.10/32"]
    environment:
      OILPIPE_CONFIG_DIR: /etc/oilpipe
    volumes:
      - ../config:/etc/oilpipe:ro
    networks: [pipeline]
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 5020), 2).close()"]
      interval: 10s
      timeout: 3s
      retries: 3
    restart: unless-stopped
    read_only: true
    tmpfs: [/tmp]
    security_opt: ["no-new-privileges:true"]
    cap_drop: [ALL]

  controller:
    image: oilpipe:0.1.0
    # deploy/config/service.toml (plant host, probes on 0.0.0.0:9108, state on the volume) is laid over
    # config/service.toml. Users: docker compose run --rm controller dispatch-user add NAME --role operator
    #   --file /var/lib/oilpipe/pki/users.toml  (the server certificate is created in pki on first start)
    command: ["controller", "--config", "/etc/oilpipe/service.toml"]
    environment:
      OILPIPE_CONFIG_DIR: /etc/oilpipe
    depends_on:
      plant:
        condition: service_healthy
    volumes:
      - ../config:/etc/oilpipe:ro
      - ./config/service.toml:/etc/oilpipe/service.toml:ro
      - ./config/dispatch.container.toml:/etc/oilpipe/dispatch.container.toml:ro
      - historian:/var/lib/oilpipe/data
      - pki:/var/lib/oilpipe/pki
    ports:
      - "4840:4840"   # dispatch OPC UA for the operators' clients (the only published port)
    healthcheck:
      test: ["CMD", "python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:9108/healthz', timeout=2).status == 200 else 1)"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 20s
    networks:
      pipeline:
        ipv4_address: 172.28.0.10   # the plant's only allowed writer
    restart: unless-stopped
    read_only: true
    tmpfs: [/tmp]
    security_opt: ["no-new-privileges:true"]
    cap_drop: [ALL]
    stop_grace_period: 10s

  prometheus:
    # a registry image: by digest (prom/prometheus v2.53.0, the multi-arch manifest list)
    image: prom/prometheus:v2.53.0@sha256:075b1ba2c4ebb04bc3a6ab86c06ec8d8099f8fda1c96ef6d104d9bb1def1d8bc
    profiles: [monitoring]
    # deploy/prometheus.yml loads the rules by a path relative to itself: prometheus/alerts.yml
    command: ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus"]
    volumes:
      - ./prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./prometheus:/etc/prometheus/prometheus:ro   # alerts.yml (and its promtool tests)
      - prometheus-data:/prometheus
    networks: [pipeline]
    ports:
      - "127.0.0.1:9090:9090"   # the UI, the alerts at /alerts
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:9090/-/ready"]
      interval: 10s
      timeout: 3s
      retries: 3
    restart: unless-stopped
    security_opt: ["no-new-privileges:true"]
    cap_drop: [ALL]

  grafana:
    # a registry image: by digest (grafana/grafana 11.1.0, the multi-arch manifest list)
    image: grafana/grafana:11.1.0@sha256:079600c9517b678c10cda6006b4487d3174512fd4c6cface37df7822756ed7a5
    profiles: [monitoring]
    depends_on:
      prometheus:
        condition: service_healthy
    environment:
      # Provisioned: the Prometheus datasource and the oilpipe dashboard (deploy/grafana/). Anonymous
      # visitors are viewers (the port is on 127.0.0.1 only); admin/admin signs in to change things.
      GF_PATHS_PROVISIONING: /etc/grafana/provisioning
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_USERS_ALLOW_SIGN_UP: "false"
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /etc/grafana/dashboards/oilpipe.json
      GF_LOG_MODE: console
      GF_ANALYTICS_REPORTING_ENABLED: "false"
      GF_ANALYTICS_CHECK_FOR_UPDATES: "false"
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/etc/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    networks: [pipeline]
    ports:
      - "127.0.0.1:3000:3000"
    restart: unless-stopped
    security_opt: ["no-new-privileges:true"]
    cap_drop: [ALL]

networks:
  pipeline:
    driver: bridge
    internal: false
    ipam:
      config:
        - subnet: 172.28.0.0/24   # fixed: the controller keeps its address, the plant its allowed writer

volumes:
  historian:
  pki:
  prometheus-data:
  grafana-data:
