# The controller's configuration. Replace the data with the files of config/ for the
# pipeline section this controller runs (kubectl create configmap ... --from-file=config/).
apiVersion: v1
kind: ConfigMap
metadata:
  name: oilpipe-config
  labels:
    app.kubernetes.io/name: oilpipe
    app.kubernetes.io/component: config
data:
  service.toml: |
    # see config/service.toml in the repository
  pipeline.toml: |
    # see config/pipeline.toml in the repository
  controller.toml: |
    # see config/controller.toml in the repository
  tags.toml: |
    # see config/tags.toml in the repository
  dispatch.toml: |
    # see config/dispatch.toml in the repository
