# The plant simulator, for hardware-in-the-loop tests on a cluster (in production the
# controller talks to the stations' real PLCs instead).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: oilpipe-plant
  labels:
    app.kubernetes.io/name: oilpipe
    app.kubernetes.io/component: plant
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: oilpipe
      app.kubernetes.io/component: plant
  template:
    metadata:
      labels:
        app.kubernetes.io/name: oilpipe
        app.kubernetes.io/component: plant
    spec:
      automountServiceAccountToken: false
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: plant
          image: oilpipe:0.1.0   # locally built, see controller-statefulset.yaml
          imagePullPolicy: IfNotPresent
          # Who reaches the Modbus port is the NetworkPolicy's job (networkpolicy.yaml: the controller pods
          # only). The station PLCs also accept writes only from their allowed writers (reads are open);
          # a pod's address is not fixed, so the allowed writers are the pod network: 10.0.0.0/8 holds the
          # common defaults (kubeadm/flannel 10.244.0.0/16, podman 10.88.0.0/16); narrow it to your
          # cluster's --cluster-cidr. If the CNI masquerades pod traffic, allow the node addresses instead.
          args: ["plant", "--host", "0.0.0.0", "--port", "5020", "--scenario", "paper", "--time-scale", "1",
                 "--allow-writer", "10.0.0.0/8"]
          env:
            - name: OILPIPE_CONFIG_DIR
              value: /etc/oilpipe
          ports:
            - name: modbus
              containerPort: 5020
          startupProbe:
            tcpSocket:
              port: modbus
            periodSeconds: 2
            failureThreshold: 30
          readinessProbe:
            tcpSocket:
              port: modbus
            periodSeconds: 5
          livenessProbe:
            tcpSocket:
              port: modbus
            periodSeconds: 10
          resources:
            requests:
              cpu: 100m
              memory: 128Mi
            limits:
              cpu: "1"
              memory: 256Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: config
              mountPath: /etc/oilpipe
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: config
          configMap:
            name: oilpipe-config
            # every key: the config files at /etc/oilpipe, the scenarios under /etc/oilpipe/scenarios, the
            # lines under /etc/oilpipe/lines
            items:
              - {key: pipeline.toml, path: pipeline.toml}
              - {key: controller.toml, path: controller.toml}
              - {key: controller-moc.toml, path: controller-moc.toml}
              - {key: tags.toml, path: tags.toml}
              - {key: plc.toml, path: plc.toml}
              - {key: dispatch.toml, path: dispatch.toml}
              - {key: service.toml, path: service.toml}
              - {key: dispatch.container.toml, path: dispatch.container.toml}
              - {key: paper.toml, path: scenarios/paper.toml}
              - {key: paper-moc.toml, path: scenarios/paper-moc.toml}
              - {key: shutdown.toml, path: scenarios/shutdown.toml}
              - {key: setpoint-steps.toml, path: scenarios/setpoint-steps.toml}
              - {key: setpoint-high.toml, path: scenarios/setpoint-high.toml}
              - {key: setpoint-unreachable.toml, path: scenarios/setpoint-unreachable.toml}
              - {key: pump-trip.toml, path: scenarios/pump-trip.toml}
              - {key: emergency-shutdown.toml, path: scenarios/emergency-shutdown.toml}
              - {key: trunk-startup.toml, path: scenarios/trunk-startup.toml}
              - {key: trunk-viscosity.toml, path: scenarios/trunk-viscosity.toml}
              - {key: trunk-station-trip.toml, path: scenarios/trunk-station-trip.toml}
              - {key: trunk-day.toml, path: scenarios/trunk-day.toml}
              - {key: trunk-520.toml, path: lines/trunk-520.toml}
        - name: tmp
          emptyDir: {}
---
apiVersion: v1
kind: Service
metadata:
  name: plant
  labels:
    app.kubernetes.io/name: oilpipe
    app.kubernetes.io/component: plant
spec:
  selector:
    app.kubernetes.io/name: oilpipe
    app.kubernetes.io/component: plant
  ports:
    - name: modbus
      port: 5020
      targetPort: modbus
