# The learner: one pod with a persistent volume (checkpoints, the replay log, scalars), a Service
# for actors and Plan clients. A restarted pod resumes the run it finds on the volume.
# TLS (optional): when the Secret `hexgait-tls` exists (tls.crt naming `hexgait-learner`,
# tls.key, ca.crt; deploy/README.md), the learner serves TLS with it and its probes check over
# TLS; without the Secret it serves plain text, unless HEXGAIT_REQUIRE_TLS is "1": then it
# refuses to start (fail closed).
# Security: the pod meets the "restricted" Pod Security Standard (non-root, no privilege
# escalation, every capability dropped, the runtime's seccomp profile; tests/k8s_manifests.rs),
# and a NetworkPolicy lets in only the hexgait pods and pods labelled hexgait.io/client=true.
apiVersion: v1
kind: Service
metadata:
  name: hexgait-learner
  labels:
    app.kubernetes.io/name: hexgait
    app.kubernetes.io/component: learner
spec:
  selector:
    app.kubernetes.io/name: hexgait
    app.kubernetes.io/component: learner
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: hexgait-learner
  labels:
    app.kubernetes.io/name: hexgait
    app.kubernetes.io/component: learner
spec:
  serviceName: hexgait-learner
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: hexgait
      app.kubernetes.io/component: learner
  template:
    metadata:
      labels:
        app.kubernetes.io/name: hexgait
        app.kubernetes.io/component: learner
    spec:
      securityContext:
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        runAsNonRoot: true
        seccompProfile:
          type: RuntimeDefault
      # A GPU node: uncomment, and request the GPU below (the learner uses CUDA when libtorch
      # in the image has it; see deploy/README.md).
      # nodeSelector:
      #   nvidia.com/gpu.present: "true"
      terminationGracePeriodSeconds: 90
      containers:
        - name: learner
          image: hexgait:0.1.0
          imagePullPolicy: IfNotPresent
          securityContext: &restricted
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          command: ["/bin/sh", "-c"]
          args:
            - >-
              if [ "$HEXGAIT_REQUIRE_TLS" = 1 ] && [ ! -f /tls/tls.crt ]; then
              echo "hexgait: HEXGAIT_REQUIRE_TLS=1 and the Secret hexgait-tls is not mounted: not serving plain text" >&2; exit 1;
              fi;
              TLS=; if [ -f /tls/tls.crt ]; then TLS="--tls-cert /tls/tls.crt --tls-key /tls/tls.key"; fi;
              if [ -f /data/run/checkpoint.json ]; then
              exec hexgait learner --out /data/run --listen 0.0.0.0:50051 --resume $TLS;
              else
              exec hexgait learner --out /data/run --listen 0.0.0.0:50051
              --env e3 --piles 150 --seed 1 $TLS;
              fi
          env:
            # "1": no TLS Secret, no learner (fail closed); anything else: TLS when the Secret
            # is there.
            - name: HEXGAIT_REQUIRE_TLS
              value: "0"
            - name: HEXGAIT_TOKEN
              valueFrom:
                secretKeyRef:
                  name: hexgait-token
                  key: token
            # The read token (Status, Describe, Plan), when the Secret has one.
            - name: HEXGAIT_READ_TOKEN
              valueFrom:
                secretKeyRef:
                  name: hexgait-token
                  key: read-token
                  optional: true
          ports:
            - name: grpc
              containerPort: 50051
          # gRPC health checking (grpc.health.v1, service ""), open without the token, asked by
          # `hexgait health` (the kubelet's own gRPC probe speaks no TLS): over TLS when the
          # Secret hexgait-tls is mounted.
          startupProbe:
            exec: &health
              command:
                - /bin/sh
                - -c
                - >-
                  if [ -f /tls/ca.crt ];
                  then exec hexgait health --server 127.0.0.1:50051 --tls-ca /tls/ca.crt --tls-domain hexgait-learner;
                  else exec hexgait health --server 127.0.0.1:50051;
                  fi
            periodSeconds: 5
            timeoutSeconds: 10
            failureThreshold: 60
          readinessProbe:
            exec: *health
            periodSeconds: 10
            timeoutSeconds: 10
          livenessProbe:
            exec: *health
            periodSeconds: 20
            timeoutSeconds: 10
            failureThreshold: 6
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
            limits:
              cpu: "4"
              memory: 16Gi
              # nvidia.com/gpu: 1
          volumeMounts:
            - name: data
              mountPath: /data
            - name: tls
              mountPath: /tls
              readOnly: true
      volumes:
        # The learner's certificate, key and CA; optional: no Secret, no TLS.
        - name: tls
          secret:
            secretName: hexgait-tls
            optional: true
            defaultMode: 0440
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 20Gi
---
# Only the hexgait pods (actors) and pods labelled hexgait.io/client=true (Plan and Status
# clients) of this namespace reach the learner's port.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: hexgait-learner
  labels:
    app.kubernetes.io/name: hexgait
    app.kubernetes.io/component: learner
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: hexgait
      app.kubernetes.io/component: learner
  policyTypes: ["Ingress"]
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/name: hexgait
        - podSelector:
            matchLabels:
              hexgait.io/client: "true"
      ports:
        - port: grpc
          protocol: TCP
