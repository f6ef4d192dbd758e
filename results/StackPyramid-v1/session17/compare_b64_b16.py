"""StackPyramid MCTD b64 against b16 (both with the drag), seed by seed: success, steps, terminal error (session 17)."""
import json, glob
b16={e['seed']:e for e in json.load(open('results/StackPyramid-v1/session17/mctd_b16_drag/mctd_b16.json'))['episodes']}
eps=[]
for d in sorted(glob.glob('results/StackPyramid-v1/session17/mctd_b64_drag_*')):
    js=glob.glob(d+'/mctd_b64.json')
    if js: eps+=json.load(open(js[0]))['episodes']
    else:
        for p in glob.glob(d+'/mctd_b64.episodes.jsonl'): eps+=[json.loads(l) for l in open(p).read().splitlines()[1:]]
same=0
for e in sorted(eps, key=lambda e:e['seed']):
    o=b16[e['seed']]
    eq = e['success_any']==o['success_any'] and abs(e['terminal_error']-o['terminal_error'])<1e-6 and e['steps']==o['steps']
    same+=eq
    print(e['seed'], 'b64', int(e['success_any']), '%.4f'%e['terminal_error'], 'b16', int(o['success_any']), '%.4f'%o['terminal_error'], 'identical' if eq else 'differs')
print(len(eps), 'identical', same, 'b64 successes', sum(e['success_any'] for e in eps), 'b16', sum(b16[e['seed']]['success_any'] for e in eps))
