# The policy server on Kubernetes:  kubectl apply -k deploy/k8s
# Replace the image with one your cluster can pull (the tag the server image was pushed under):
#   kustomize edit set image skilldiffuser-server=registry.example.com/skilldiffuser-server:0.1.0
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs: { app.kubernetes.io/name: skilldiffuser }
    includeSelectors: false
resources:
  - deployment.yaml
  - service.yaml
  - pdb.yaml
  - hpa.yaml
  - envoy.yaml
configMapGenerator:
  - name: skilldiffuser-envoy
    files: [envoy-config.yaml]
