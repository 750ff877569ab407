apiVersion: v1
kind: Service
metadata:
  name: oilpipe-controller
  labels:
    app.kubernetes.io/name: oilpipe
    app.kubernetes.io/component: controller
spec:
  selector:
    app.kubernetes.io/name: oilpipe
    app.kubernetes.io/component: controller
  ports:
    - name: opcua
      port: 4840
      targetPort: opcua
    - name: http
      port: 9108
      targetPort: http
