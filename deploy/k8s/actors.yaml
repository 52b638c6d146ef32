# Actors: each pod is one actor and its TFM workers, as containers of the pod sharing an in-memory
# /dev/shm and the iceoryx2 folder under /tmp (same user in every container). Scale with
#   kubectl scale deployment hexgait-actor --replicas=N
# TLS: when the Secret `hexgait-tls` exists, the actor checks the learner with its ca.crt (the
# only key of it mounted here); deploy/k8s/learner.yaml then serves TLS.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: hexgait-actor
  labels:
    app.kubernetes.io/name: hexgait
    app.kubernetes.io/component: actor
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: hexgait
      app.kubernetes.io/component: actor
  template:
    metadata:
      labels:
        app.kubernetes.io/name: hexgait
        app.kubernetes.io/component: actor
    spec:
      securityContext:
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        runAsNonRoot: true
      # An actor drains its spool to the learner on SIGTERM (up to 30 s).
      terminationGracePeriodSeconds: 60
      containers:
        - name: actor
          image: hexgait:latest
          imagePullPolicy: IfNotPresent
          command: ["/bin/sh", "-c"]
          # The pod name is the actor's id: stable for the pod's life, so a restarted container
          # resends its spool under the same sequence stream.
          args:
            - >-
              TLS=; if [ -f /tls/ca.crt ]; then TLS="--tls-ca /tls/ca.crt"; fi;
              exec hexgait actor --learner hexgait-learner:50051 --id "$POD_NAME"
              --spool /spool --tfm-workers 2 --tfm-group pod $TLS
          env:
            - name: POD_NAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            - name: HEXGAIT_TOKEN
              valueFrom:
                secretKeyRef:
                  name: hexgait-token
                  key: token
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 4Gi
          volumeMounts:
            - name: shm
              mountPath: /dev/shm
            - name: iceoryx
              mountPath: /tmp
            - name: spool
              mountPath: /spool
            - name: tls
              mountPath: /tls
              readOnly: true
        - name: tfm-worker-0
          image: hexgait:latest
          imagePullPolicy: IfNotPresent
          command: ["hexgait", "tfm-worker", "--group", "pod", "--id", "0"]
          resources:
            requests:
              cpu: "1"
              memory: 256Mi
            limits:
              cpu: "1"
              memory: 1Gi
          volumeMounts: &shared
            - name: shm
              mountPath: /dev/shm
            - name: iceoryx
              mountPath: /tmp
            - name: spool
              mountPath: /spool
        - name: tfm-worker-1
          image: hexgait:latest
          imagePullPolicy: IfNotPresent
          command: ["hexgait", "tfm-worker", "--group", "pod", "--id", "1"]
          resources:
            requests:
              cpu: "1"
              memory: 256Mi
            limits:
              cpu: "1"
              memory: 1Gi
          volumeMounts: *shared
      volumes:
        - name: shm
          emptyDir:
            medium: Memory
            sizeLimit: 1Gi
        - name: iceoryx
          emptyDir:
            medium: Memory
            sizeLimit: 64Mi
        - name: spool
          emptyDir: {}
        # The learner's CA certificate only; optional: no Secret, no TLS.
        - name: tls
          secret:
            secretName: hexgait-tls
            optional: true
            defaultMode: 0440
            items:
              - key: ca.crt
                path: ca.crt
