# kubectl apply -k deploy/k8s   (into the current namespace; the adapter rules go to the `monitoring` namespace)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
  - servicemonitor.yaml
  - prometheus-adapter-rules.yaml
images:
  - name: corrmamba
    newTag: 0.1.0
