apiVersion: v1
kind: Service
metadata:
  name: corrmamba
  labels:
    app.kubernetes.io/name: corrmamba
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: corrmamba
  ports:
    - name: http
      port: 80
      targetPort: http
      protocol: TCP
