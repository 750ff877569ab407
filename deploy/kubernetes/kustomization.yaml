# One controller per pipeline section: an overlay per section sets a name suffix and
# its own config, e.g.  kustomize edit set namesuffix -- -section-a
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - configmap.yaml
  - secret.yaml
  - controller-statefulset.yaml
  - controller-service.yaml
  - plant-sim.yaml
labels:
  - pairs:
      app.kubernetes.io/part-of: oilpipe
