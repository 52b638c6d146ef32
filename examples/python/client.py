#!/usr/bin/env python3
"""A hexgait client in Python: asks a Planner (`hexgait serve` or a learner) for a plan, and a
learner for its Status.

Generate the stubs first (see README.md), then:

    python client.py --server 127.0.0.1:50051 --env e3 --piles 150 --seed 1 \
        --start 0.3,0.6 --target 0.9,0.6 [--token T] [--status]

Prints the plan as one JSON object (steps, success, aes, policy_version) on stdout.
"""
import argparse
import json
import sys

import grpc

import hexgait.v1.hexgait_pb2 as pb
import hexgait.v1.hexgait_pb2_grpc as rpc


def xy(s):
    x, y = (float(v) for v in s.split(","))
    return pb.Point2(x=x, y=y)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--server", default="127.0.0.1:50051")
    ap.add_argument("--env", default="e3")
    ap.add_argument("--piles", type=int, default=150)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--start", type=xy, required=True)
    ap.add_argument("--target", type=xy, required=True)
    ap.add_argument("--max-steps", type=int, default=None)
    ap.add_argument("--token", default=None)
    ap.add_argument("--status", action="store_true", help="also ask a learner for its Status")
    a = ap.parse_args()

    metadata = [("authorization", f"Bearer {a.token}")] if a.token else None
    with grpc.insecure_channel(a.server) as channel:
        planner = rpc.PlannerStub(channel)
        req = pb.PlanRequest(env=a.env, piles=a.piles, seed=a.seed, start=a.start, target=a.target)
        if a.max_steps is not None:
            req.max_steps = a.max_steps
        try:
            reply = planner.Plan(req, metadata=metadata, timeout=60)
        except grpc.RpcError as e:
            print(f"plan refused: {e.code().name}: {e.details()}", file=sys.stderr)
            return 2
        out = {
            "method": reply.method,
            "policy_version": reply.policy_version,
            "success": reply.success,
            "aes": reply.aes,
            "steps_tried": reply.steps_tried,
            "steps": [
                {
                    "phases": [pb.Phase.Name(p) for p in s.phases],
                    "com": [s.com.x, s.com.y, s.com.z],
                    "feet": [[f.x, f.y, f.z] for f in s.feet],
                    "feasible": s.feasible,
                }
                for s in reply.steps
            ],
        }
        if a.status:
            st = rpc.LearnerStub(channel).Status(pb.StatusRequest(), metadata=metadata, timeout=10)
            out["status"] = {"replay_size": st.replay_size, "updates": st.updates,
                             "policy_version": st.policy_version}
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
