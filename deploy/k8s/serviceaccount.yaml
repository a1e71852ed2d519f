# Its own identity, with no RBAC bindings and no mounted token (automountServiceAccountToken: false): the
# service never calls the Kubernetes API, and policies (NetworkPolicy peers, image pull secrets, audit) can
# name it.
apiVersion: v1
kind: ServiceAccount
metadata:
  name: corrmamba
  labels:
    app.kubernetes.io/name: corrmamba
automountServiceAccountToken: false
