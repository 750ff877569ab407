# One controller per pipeline section: a StatefulSet of one replica (never two writers
# on the same stations), with a persistent volume for its historian and warm-restart state.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: oilpipe-controller
  labels:
    app.kubernetes.io/name: oilpipe
    app.kubernetes.io/component: controller
spec:
  serviceName: oilpipe-controller
  replicas: 1
  podManagementPolicy: OrderedReady
  selector:
    matchLabels:
      app.kubernetes.io/name: oilpipe
      app.kubernetes.io/component: controller
  template:
    metadata:
      labels:
        app.kubernetes.io/name: oilpipe
        app.kubernetes.io/component: controller
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9108"
    spec:
      automountServiceAccountToken: false   # the controller never talks to the Kubernetes API
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      terminationGracePeriodSeconds: 15
      containers:
        - name: controller
          # Built from this repository's Dockerfile (no registry image): a tag, since a digest exists only
          # once the image is pushed. Pushed to your registry, refer to it by digest:
          #   image: registry.example/oilpipe@sha256:...   (kustomize edit set image oilpipe=...@sha256:...)
          image: oilpipe:0.1.0
          imagePullPolicy: IfNotPresent
          args: ["controller", "--config", "/etc/oilpipe/service.toml"]
          env:
            - name: OILPIPE_CONFIG_DIR
              value: /etc/oilpipe
          ports:
            - name: opcua
              containerPort: 4840
            - name: http
              containerPort: 9108
          # Start-up (configs, historian check, warm restart, the first plant contact): up to 60 s;
          # liveness and readiness begin after it.
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            failureThreshold: 30
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            failureThreshold: 3
          resources:
            requests:
              cpu: 250m
              memory: 256Mi
            limits:
              cpu: "1"
              memory: 512Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: config
              mountPath: /etc/oilpipe
              readOnly: true
            - name: secrets
              mountPath: /var/lib/oilpipe/pki
              readOnly: true
            - name: data
              mountPath: /var/lib/oilpipe/data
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
        - name: secrets
          secret:
            secretName: oilpipe-secrets
            # Flat secret keys laid out as the dispatch server expects them.
            items:
              - key: users.toml
                path: users.toml
              - key: server_cert.der
                path: server_cert.der
              - key: server_key.pem
                path: server_key.pem
              - key: operator-client.der
                path: trusted/operator-client.der
        - name: tmp
          emptyDir: {}
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 2Gi
