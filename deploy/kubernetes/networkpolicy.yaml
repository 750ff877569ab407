# Modbus TCP has no authentication: only the controller may reach the plant's Modbus port, and from
# outside the cluster only the dispatch OPC UA port comes in. Every oilpipe pod is selected by a
# policy with an Ingress rule, so whatever is not allowed here is dropped (with a CNI that enforces
# NetworkPolicy: Calico, Cilium, ...; flannel alone does not). The kubelet's probes are not
# affected. Prometheus reaches the controller's metrics port from pods labelled
# app.kubernetes.io/name=prometheus, in any namespace.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: oilpipe-plant-modbus
  labels:
    app.kubernetes.io/name: oilpipe
    app.kubernetes.io/component: plant
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: oilpipe
      app.kubernetes.io/component: plant
  policyTypes: ["Ingress"]
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/name: oilpipe
              app.kubernetes.io/component: controller
      ports:
        - protocol: TCP
          port: 5020
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: oilpipe-controller
  labels:
    app.kubernetes.io/name: oilpipe
    app.kubernetes.io/component: controller
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: oilpipe
      app.kubernetes.io/component: controller
  policyTypes: ["Ingress"]
  ingress:
    - ports:  # the operators' OPC UA clients, from anywhere
        - protocol: TCP
          port: 4840
    - from:
        - namespaceSelector: {}
          podSelector:
            matchLabels:
              app.kubernetes.io/name: prometheus
      ports:
        - protocol: TCP
          port: 9108
