# kubectl apply -k deploy/kubernetes/    (after the secret: see below)
#
# The ConfigMaps are generated from config/ (deploy/config/ lays the container's service.toml over
# config/service.toml); their names carry a hash of the content, and the pods follow them.
#
# The secret is NOT part of this set (an apply must never overwrite it): create it once, from real
# files, before the first apply, and rotate it the same way (docs/deployment.md):
#   oilpipe dispatch-user --file users.toml add alice --role operator
#   kubectl create secret generic oilpipe-secrets --from-file=users.toml \
#     --from-file=server_cert.der --from-file=server_key.pem --from-file=operator-client.der
#
# One controller per pipeline section: an overlay per section sets a name suffix and its own config,
# e.g.  kustomize edit set namesuffix -- -section-a
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../config
  - controller-statefulset.yaml
  - controller-service.yaml
  - plant-sim.yaml
  - networkpolicy.yaml
labels:
  - pairs:
      app.kubernetes.io/part-of: oilpipe
