# Actors: each pod is one actor and its TFM workers, as containers of the pod sharing an in-memory
# /dev/shm and the iceoryx2 folder under /tmp (same user in every container). A StatefulSet, so
# each actor keeps its spool on a volume claim of its own across reschedules (a sealed batch is
# never lost, docs/service.md) and its id (the pod name) with it. Scale with
#   kubectl scale statefulset hexgait-actor --replicas=N
# TLS: when the Secret `hexgait-tls` exists, the actor checks the learner with its ca.crt (the
# only key of it mounted here); deploy/k8s/learner.yaml then serves TLS. HEXGAIT_REQUIRE_TLS
# "1": no Secret, no actor (fail closed).
# Security: "restricted" Pod Security Standard (tests/k8s_manifests.rs).
# Probes: no role of this pod serves a port, so each is probed for a stopped, traced or dead
# main process (/proc/1/status: a frozen container is restarted).
apiVersion: v1
kind: Service
metadata:
  name: hexgait-actor
  labels:
    app.kubernetes.io/name: hexgait
    app.kubernetes.io/component: actor
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: hexgait
    app.kubernetes.io/component: actor
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: hexgait-actor
  labels:
    app.kubernetes.io/name: hexgait
    app.kubernetes.io/component: actor
spec:
  serviceName: hexgait-actor
  podManagementPolicy: Parallel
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
        seccompProfile:
          type: RuntimeDefault
      # An actor drains its spool to the learner on SIGTERM (up to 30 s).
      terminationGracePeriodSeconds: 60
      containers:
        - name: actor
          image: hexgait:0.1.0
          imagePullPolicy: IfNotPresent
          securityContext: &restricted
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          livenessProbe: &alive
            exec:
              command: ["/bin/sh", "-c", "! grep -q '^State:[[:space:]]*[TtZX]' /proc/1/status"]
            periodSeconds: 20
            timeoutSeconds: 5
            failureThreshold: 3
          command: ["/bin/sh", "-c"]
          # The pod name is the actor's id: stable for the pod's life, so a restarted container
          # resends its spool under the same sequence stream.
          args:
            - >-
              if [ "$HEXGAIT_REQUIRE_TLS" = 1 ] && [ ! -f /tls/ca.crt ]; then
              echo "hexgait: HEXGAIT_REQUIRE_TLS=1 and the Secret hexgait-tls is not mounted: not connecting in plain text" >&2; exit 1;
              fi;
              TLS=; if [ -f /tls/ca.crt ]; then TLS="--tls-ca /tls/ca.crt"; fi;
              exec hexgait actor --learner hexgait-learner:50051 --id "$POD_NAME"
              --spool /spool --tfm-workers 2 --tfm-group pod $TLS
          env:
            - name: POD_NAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            - name: HEXGAIT_REQUIRE_TLS
              value: "0"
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
          image: hexgait:0.1.0
          imagePullPolicy: IfNotPresent
          securityContext: *restricted
          livenessProbe: *alive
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
          image: hexgait:0.1.0
          imagePullPolicy: IfNotPresent
          securityContext: *restricted
          livenessProbe: *alive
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
        # The learner's CA certificate only; optional: no Secret, no TLS.
        - name: tls
          secret:
            secretName: hexgait-tls
            optional: true
            defaultMode: 0440
            items:
              - key: ca.crt
                path: ca.crt
  volumeClaimTemplates:
    # The actor's spool: sealed batches wait here until the learner acknowledges them.
    - metadata:
        name: spool
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 2Gi
