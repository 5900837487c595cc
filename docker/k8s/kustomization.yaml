# kubectl apply -k docker/k8s
# Override the image with:  cd docker/k8s && kustomize edit set image detarnet=REGISTRY/detarnet:TAG
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
images:
  - name: detarnet
    newName: detarnet
    newTag: "0.1.0"
