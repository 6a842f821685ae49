import time, numpy as np, gymnasium as gym, chained_env
n=4096
ours = gym.make_vec("ChainedTracking-v0", num_envs=n, vectorization_mode="vector_entry_point")
peer = gym.make_vec("CartPole-v1", num_envs=n, vectorization_mode="vector_entry_point")
ours.action_space.seed(0); peer.action_space.seed(0)
A=[ours.action_space.sample() for _ in range(100)]; P=[peer.action_space.sample() for _ in range(100)]
Z=[np.zeros((n,2),np.float32)]*100
def rate(e,acts):
    e.reset(seed=0); t=time.perf_counter()
    for a in acts: e.step(a)
    return (time.perf_counter()-t)/len(acts)*1e6
res=[]
for r in range(5):
    res.append((rate(ours,A),rate(ours,Z),rate(peer,P)))
res=np.array(res); print("us/step ours random, zero, peer:", np.median(res,0), "ratio random", np.median(res[:,2]/res[:,0]), "zero", np.median(res[:,2]/res[:,1]))
import cProfile,pstats
ours.reset(seed=0)
cProfile.run("for a in A: ours.step(a)", "/tmp/p16a")
pstats.Stats("/tmp/p16a").sort_stats("tottime").print_stats(8)
