"""How well a placement built from a finished bench run's verified homographies predicts the true
pairs: chained breadth first in photo-id order (the old placement) against a spanning forest of
the most inliers first (src/overlaps/placement.rs). Reference homographies come from a second run's
database (e.g. one way); docs/evaluation.md, "The placement, along the strongest pairs".

    python3 scripts/lab/placement_check.py WORK/retrieval WORK/one-way WORK/sim-manual-80-2/overlaps.json
"""
import sqlite3,json,sys
import numpy as np
from collections import deque
def load(run):
    c=sqlite3.connect(run+'/trestle.db')
    names={i:(f,w,h) for i,f,w,h in c.execute("select id,file_name,width,height from images")}
    E={}
    for a,b,h,inl,pred in c.execute("select image_a,image_b,homography,inliers,predicted from overlaps where verified=1"):
        if h: E[(names[a][0],names[b][0])]=(np.array(json.loads(h)),inl)
    V={(names[a][0],names[b][0]) for a,b in c.execute("select image_a,image_b from overlaps where verified=1")}
    size={f:(w,h) for f,w,h in names.values()}
    return E,V,size
def bfs(E):
    nxt={}
    for (a,b),(h,_) in E.items():
        nxt.setdefault(a,[]).append((b,h)); nxt.setdefault(b,[]).append((a,np.linalg.inv(h)))
    at={};g=0
    for r in sorted(nxt):
        if r in at: continue
        at[r]=(g,np.eye(3)); q=deque([r])
        while q:
            x=q.popleft(); tx=at[x][1]
            for y,hxy in sorted(nxt[x],key=lambda t:t[0]):
                if y in at: continue
                at[y]=(g,tx@np.linalg.inv(hxy)); q.append(y)
        g+=1
    return at
def mst(E):
    # max spanning tree by inliers, then bfs on tree
    parent={}
    def f(x):
        while parent.setdefault(x,x)!=x: x=parent[x]
        return x
    T={}
    for e,(h,inl) in sorted(E.items(),key=lambda t:-t[1][1]):
        ra,rb=f(e[0]),f(e[1])
        if ra!=rb: parent[ra]=rb; T[e]=(h,inl)
    return bfs(T)
def between(at,a,b):
    if a not in at or b not in at or at[a][0]!=at[b][0]: return None
    return np.linalg.inv(at[b][1])@at[a][1]
def err(h1,h2,size_a,size_b):
    w,h=size_a; p=np.array([[0,0,1],[w,0,1],[0,h,1],[w,h,1]],float).T
    d=h1@p; q=h2@p; d=d[:2]/d[2]; q=q[:2]/q[2]
    return np.median(np.hypot(*(d-q)))/np.hypot(*size_b)
both=load(sys.argv[1]); one=load(sys.argv[2])
truth=json.load(open(sys.argv[3])); tp={(p['a'],p['b']) for p in truth['pairs']}
lost=[p for p in tp if p in one[1] and p not in both[1]]
print('lost',len(lost), 'gained',len([p for p in tp if p in both[1] and p not in one[1]]))
for name,fn in [('bfs',bfs),('mst',mst)]:
    at=fn(both[0]); errs=[]
    for a,b in lost:
        ref=one[0].get((a,b))
        pr=between(at,a,b)
        errs.append(None if ref is None or pr is None else round(err(pr,ref[0],both[2][a],both[2][b]),3))
    print(name,errs)
    # over all one-way-verified true pairs: how many predicted within 5%
    ok=bad=none=0
    for p in tp:
        ref=one[0].get(p)
        if ref is None: continue
        pr=between(at,*p)
        if pr is None: none+=1
        elif err(pr,ref[0],both[2][p[0]],both[2][p[1]])<0.05: ok+=1
        else: bad+=1
    print(' all true pairs w/ one-way H: ok',ok,'bad',bad,'unplaced',none)
