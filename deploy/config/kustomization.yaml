# config/ as ConfigMaps, with the container's service.toml (plant host, probes on 0.0.0.0:9100, state
# on the data volume) in place of config/service.toml and the container's dispatch config beside it.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../config
configMapGenerator:
  - name: oilpipe-config
    behavior: merge
    files:
      - service.toml
      - dispatch.container.toml
