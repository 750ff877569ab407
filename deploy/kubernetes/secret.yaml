# Users (hashed passwords) and the OPC UA certificates. Ships empty on purpose: there is
# no default password. Create it from real files:
#   kubectl create secret generic oilpipe-secrets \
#     --from-file=users.toml --from-file=server_cert.der --from-file=server_key.pem \
#     --from-file=trusted/ --dry-run=client -o yaml | kubectl apply -f -
apiVersion: v1
kind: Secret
metadata:
  name: oilpipe-secrets
  labels:
    app.kubernetes.io/name: oilpipe
    app.kubernetes.io/component: secrets
type: Opaque
data: {}
