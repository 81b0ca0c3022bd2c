# kubectl apply -k deploy/k8s   (podmonitor.yaml is left out: it needs the
# Prometheus Operator's CRDs; apply it by hand where they exist.)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
images:
  - name: pmg
    newTag: 0.1.0
