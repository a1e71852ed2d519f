# kubectl apply -k deploy/k8s   (into the current namespace). prometheus-adapter's rules for the HPA's Pods
# metrics are Helm values of the adapter's own release: deploy/prometheus-adapter/values.yaml.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - serviceaccount.yaml
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
  - networkpolicy.yaml
  - servicemonitor.yaml
  - prometheusrule.yaml
images:
  - name: corrmamba
    newTag: 0.1.0
