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
    # deploy/config/service.toml of the repository (plant host, probes on 0.0.0.0:9100, state on the volume)
    io = "modbus"
    [plant]
    host = "plant"
    port = 5020
    [telemetry]
    host = "0.0.0.0"
    port = 9100
    [historian]
    path = "/var/lib/oilpipe/data/historian.sqlite"
    [state]
    path = "/var/lib/oilpipe/data/controller-state.json"
    [dispatch]
    enabled = true
    config = "/etc/oilpipe/dispatch.container.toml"
  dispatch.container.toml: |
    # deploy/config/dispatch.container.toml of the repository
    endpoint = "opc.tcp://0.0.0.0:4840/oilpipe/controller"
    [security]
    certificate = "/var/lib/oilpipe/pki/server_cert.der"
    private_key = "/var/lib/oilpipe/pki/server_key.pem"
    trusted_dir = "/var/lib/oilpipe/pki/trusted"
    crl_dir = "/var/lib/oilpipe/pki/crl"
    rejected_dir = "/var/lib/oilpipe/data/rejected"
    users_file = "/var/lib/oilpipe/pki/users.toml"
    [history]
    database = "/var/lib/oilpipe/data/dispatch_history.sqlite"
  pipeline.toml: |
    # see config/pipeline.toml in the repository
  controller.toml: |
    # see config/controller.toml in the repository
  tags.toml: |
    # see config/tags.toml in the repository
  dispatch.toml: |
    # see config/dispatch.toml in the repository
  plc.toml: |
    # see config/plc.toml in the repository
---
# The scenarios, mounted at /etc/oilpipe/scenarios (a ConfigMap is flat):
#   kubectl create configmap oilpipe-scenarios --from-file=config/scenarios/
apiVersion: v1
kind: ConfigMap
metadata:
  name: oilpipe-scenarios
  labels:
    app.kubernetes.io/name: oilpipe
    app.kubernetes.io/component: config
data:
  paper.toml: |
    # see config/scenarios/paper.toml in the repository
