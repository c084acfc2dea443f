"""Compare two closed-loop JSONL runs of one config episode by episode: usage compare_runs.py OLD.jsonl NEW.jsonl [NEW2.jsonl ...].
Prints the episodes whose success or action stream (actions_sha256) differ, then the totals."""
import json, sys
def load(fs):
    r = {}
    for f in fs:
        for l in open(f):
            d = json.loads(l); r[(d['task'], d['episode'])] = d
    return r
old = load([sys.argv[1]]); new = load(sys.argv[2:])
same = diff = 0
for k, d in sorted(new.items()):
    o = old[k]
    eq = o['actions_sha256'] == d['actions_sha256']
    same += eq; diff += not eq
    if o['success'] != d['success'] or not eq:
        print(k, 'old', o['success'], o['steps'], 'new', d['success'], d['steps'], 'same actions' if eq else 'actions differ')
print(f"{len(new)} episodes: identical actions {same}, different {diff}; successes old {sum(old[k]['success'] for k in new)} new {sum(d['success'] for d in new.values())}")
