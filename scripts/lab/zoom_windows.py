"""How each photo of uav75's true pairs (and a 2.5x close-up made from DSC00553) ranks the other
by the CNN descriptor alone, whole photos against windows of them: the experiment that chose
vision::descriptor::REGIONS (docs/evaluation.md, "Zoomed views").

    /path/to/venv/bin/python scripts/lab/zoom_windows.py t4 [--data ../shared/data]

Needs numpy, pillow and onnxruntime (the training venv of models/training/requirements.txt).
Grids: whole (none), q4 (quarters), h9 (nine half-size windows), t4 (four of 0.6 a side).
"""
import json,time,sys,os,argparse
import numpy as np, onnxruntime as ort
from PIL import Image
ap=argparse.ArgumentParser(); ap.add_argument('grid'); ap.add_argument('--data',default='../shared/data')
args=ap.parse_args()
repo=os.path.join(os.path.dirname(os.path.abspath(__file__)),'..','..')
so=ort.SessionOptions(); so.intra_op_num_threads=2
s=ort.InferenceSession(os.path.join(repo,'models/descriptor-effnetlite0-gem.onnx'),so,providers=['CPUExecutionProvider'])
inp=s.get_inputs()[0].name
d=json.load(open(os.path.join(repo,'docs/bench/uav75-pairs.json')))
photos={p['name']:os.path.join(args.data,p['photo']) for p in d['photos']}
def desc(im):
    a=np.asarray(im.resize((448,448),Image.BOX),np.float32)/255.
    v=s.run(None,{inp:a.transpose(2,0,1)[None]})[0].ravel(); return v/np.linalg.norm(v)
def regions(im,grid):
    W,H=im.size; out=[]
    for side,offs in grid:
        for oy in offs:
            for ox in offs:
                out.append(im.crop((int(ox*W),int(oy*H),int((ox+side)*W),int((oy+side)*H))))
    return out
GRIDS={'whole':[],'h9':[(0.5,[0,0.25,0.5])],'q4':[(0.5,[0,0.5])],'t4':[(0.6,[0,0.4])], 'h9+t4':[(0.5,[0,0.25,0.5]),(0.6,[0,0.4])]}
g=GRIDS[args.grid]
# close-up of DSC00553
ov=Image.open(photos['train_DSC00553']).convert('RGB'); W,H=ov.size
cw,ch=int(W/2.5),int(H/2.5)
cu=ov.crop((W*3//10,H*35//100,W*3//10+cw,H*35//100+ch)).resize((W,H),Image.BILINEAR)
ims={k:Image.open(v).convert('RGB') for k,v in photos.items()}; ims['closeup']=cu
t=time.time(); whole={k:desc(im) for k,im in ims.items()}; tw=(time.time()-t)/len(ims)
t=time.time(); reg={k:np.stack([desc(r) for r in regions(im,g)]) if g else np.zeros((0,len(whole[k]))) for k,im in ims.items()}; tr=(time.time()-t)/len(ims)
print('ms per photo whole %.0f regions %.0f (%d regions)'%(tw*1000,tr*1000,len(reg['closeup'])))
names=list(ims)
def score(a,b,mode):
    w=float(whole[a]@whole[b])
    if mode=='whole': return w
    return max([w]+list(reg[a]@whole[b])+list(reg[b]@whole[a]))
def rank(a,b,mode):
    sc=sorted(((score(a,x,mode),x) for x in names if x!=a),reverse=True)
    return [x for _,x in sc].index(b)+1
pairs=[('train_DSC00553','closeup',2.5)]+[(c['a'],c['b'],c['scale']) for c in d['candidates'] if c['kept']]
print('(pair, scale, rank of b from a, rank of a from b)')
for mode in ['whole','region']:
    print(mode,[(a[-6:],b[-6:],round(max(sc,1/sc),1),rank(a,b,mode),rank(b,a,mode)) for a,b,sc in pairs])
