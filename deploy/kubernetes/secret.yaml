# Users (hashed passwords) and the OPC UA certificates. Ships empty on purpose: there is
# no default password. Create it from real files:
#   oilpipe dispatch-user --file users.toml add alice --role operator
#   kubectl create secret generic oilpipe-secrets \
#     --from-file=users.toml --from-file=server_cert.der --from-file=server_key.pem \
#     --from-file=operator-client.der --dry-run=client -o yaml | kubectl apply -f -
# The StatefulSet maps the keys to pki/users.toml, pki/server_*.* and pki/trusted/ (one item per
# trusted client certificate: add an item there for each further client).
apiVersion: v1
kind: Secret
metadata:
  name: oilpipe-secrets
  labels:
    app.kubernetes.io/name: oilpipe
    app.kubernetes.io/component: secrets
type: Opaque
data: {}
