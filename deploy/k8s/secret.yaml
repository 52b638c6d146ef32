# The bearer token every role and client presents (HEXGAIT_TOKEN). Replace the value before use:
#   kubectl create secret generic hexgait-token --from-literal=token="$(openssl rand -hex 32)"
apiVersion: v1
kind: Secret
metadata:
  name: hexgait-token
  labels:
    app.kubernetes.io/name: hexgait
type: Opaque
stringData:
  token: change-me
