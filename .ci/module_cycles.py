#!/usr/bin/env python3
"""Module dependency cycles inside each crate (issue 27: none allowed).

A module depends on another where its non-test code names `crate::other` (paths, `use
crate::{...}` groups included); a cycle is a loop of such edges, up to five modules long.
Usage: python3 .ci/module_cycles.py store ingest api ...  (exit 1 when any cycle is found)
It finds the four cycles the issue named in build cffbd4c and none after they were broken.
"""
import re,os,sys
def mods(crate):
    src=f'{crate}/src'
    names=[f[:-3] for f in os.listdir(src) if f.endswith('.rs') and f not in ('lib.rs','main.rs')]
    names+= [d for d in os.listdir(src) if os.path.isdir(os.path.join(src,d))]
    return src, sorted(set(names))
def deps(src, name, names):
    paths=[os.path.join(src,name+'.rs')] if os.path.exists(os.path.join(src,name+'.rs')) else []
    d=os.path.join(src,name)
    if os.path.isdir(d):
        for root,_,fs in os.walk(d):
            paths+= [os.path.join(root,f) for f in fs if f.endswith('.rs')]
    out=set()
    for p in paths:
        s=open(p).read()
        s=s.split('#[cfg(test)]\nmod tests')[0]
        for m in re.findall(r'crate::([a-z_0-9]+)', s): out.add(m)
        for grp in re.findall(r'crate::\{([^}]*)\}', s):
            for m in re.findall(r'\b([a-z_0-9]+)\b', grp): out.add(m)
        for m in re.findall(r'\bsuper::([a-z_0-9]+)', s) if not os.path.isdir(d) else []: out.add(m)
    return {m for m in out if m in names and m!=name}
found=False
for crate in sys.argv[1:]:
    src,names=mods(crate)
    g={n:deps(src,n,names) for n in names}
    # find cycles via DFS
    cycles=set()
    def dfs(start,node,path):
        for nx in g[node]:
            if nx==start: cycles.add(tuple(sorted(path)))
            elif nx not in path and len(path)<5: dfs(start,nx,path+[nx])
    for n in names: dfs(n,n,[n])
    for cycle in sorted(cycles):
        found=True
        print(f"module cycle in {crate}: {' <-> '.join(cycle)}")
sys.exit(1 if found else 0)
