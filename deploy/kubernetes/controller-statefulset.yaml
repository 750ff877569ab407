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
        prometheus.io/port: "9100"
    spec:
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
              containerPort: 9100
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
            initialDelaySeconds: 20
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
            - name: scenarios
              mountPath: /etc/oilpipe/scenarios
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
        - name: scenarios
          configMap:
            name: oilpipe-scenarios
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
