// Own timing harness (not part of the cschen1205 code): per-decision latency of the
// Java TD-FALCON (com.github.cschen1205.falcon.TDFalcon, java-ann-falcon @ 0a312e7).
//
// One decision = what TDFalconNavAgent does per step, minus the minefield:
//   a = ai.selectActionId(state, allActions, null)   // epsilon-greedy; on the greedy branch
//                                                     // it computes Q(s,a) for all 5 actions
//   ai.learnQ(state, a, nextState, allActions, r, null)  // Q-learning TD target (searchQ(s,a),
//                                                     // max_a' Q(s',a')), then Falcon.learn():
//                                                     // resonance search + learnTemplate / overwrite / new node
// The QValueProvider is null (no minefield, so no injected Q for mine/target hits).
import com.github.cschen1205.falcon.*;

import java.util.*;

public class FalconBench {
    static final int NUM_SONAR = 5;          // MineFieldSimulatorConfig.numSonarInput = 10 (5 sonars, complement coded)
    static final int NUM_BEARING = 8;        // numBearingInput = 8 (one-hot, not complement coded)
    static final int NUM_STATE = 2 * NUM_SONAR + NUM_BEARING; // 18
    static final int NUM_ACTION = 5;         // FalconNavAgent.numAction

    static double qEpsilon = 0.005;          // overridden by -Deps=...

    // state coding exactly as FalconNavAgent.setState (numAVSonarInput = numRangeInput = 0)
    static double[] codeState(double[] sonar, int bearing) {
        double[] s = new double[NUM_STATE];
        for (int i = 0; i < NUM_SONAR; ++i) { s[i] = sonar[i]; s[i + NUM_SONAR] = 1 - sonar[i]; }
        s[2 * NUM_SONAR + bearing] = 1.0;
        return s;
    }

    // minefield-like sonar reading: 0 (mine adjacent) or 1/r, r = 1..16 (AutonomousVehicle.getSonar)
    static double sonarValue(Random rng) {
        int r = rng.nextInt(17);
        return r == 0 ? 0.0 : 1.0 / r;
    }

    static List<double[]> distinctStates(int n, Random rng) {
        Set<String> seen = new HashSet<>();
        List<double[]> out = new ArrayList<>(n);
        while (out.size() < n) {
            double[] sonar = new double[NUM_SONAR];
            for (int i = 0; i < NUM_SONAR; ++i) sonar[i] = sonarValue(rng);
            int b = rng.nextInt(NUM_BEARING);
            double[] s = codeState(sonar, b);
            if (seen.add(Arrays.toString(s))) out.add(s);
        }
        return out;
    }

    static FalconConfig javaDefaultConfig() {
        FalconConfig c = new FalconConfig();   // Java defaults kept: alpha .1/.1/.1, beta 1/1/1,
        c.numState = NUM_STATE;                // rho .2/.2/.5, gamma 1/1/1, FuzzyART, isBounded
        c.numAction = NUM_ACTION;              // as MineFieldSimulatorQ.main sets them
        c.numReward = 2;
        return c;
    }

    // diagnostic only (-Ddiag=true): counts Falcon.compete() calls via its protected hook;
    // each searchQ makes one (11 per decision), the rest are resonance-search iterations in learn()
    static boolean diag = Boolean.getBoolean("diag");
    static long competes = 0;
    static class CountingTDFalcon extends TDFalcon {
        CountingTDFalcon(FalconConfig c) { super(c); }
        @Override protected void onChoiceCompeted(int J) { competes++; }
    }

    static TDFalcon newAgent() {
        TDFalcon ai = diag ? new CountingTDFalcon(javaDefaultConfig()) : new TDFalcon(javaDefaultConfig()); // TDMethod.QLearn, QAlpha 0.5 (defaults)
        ai.QGamma = 0.9;          // MineFieldSimulatorQ: delayed reward -> setQGamma(0.9)
        ai.QEpsilon = qEpsilon;
        return ai;
    }

    // Grow to n nodes through the public API: Falcon.nodes.add(new FalconNode(state, action, reward)),
    // one node per distinct random state, random one-hot action, reward vector [q, 1-q].
    // (Presenting them through Falcon.learn with state vigilance 1 gives the same nodes but costs
    //  O(n^2) per presentation in the Java's resonance loop, i.e. hours at 10000 nodes.)
    static List<double[]> grow(TDFalcon ai, int n, Random rng) {
        List<double[]> states = distinctStates(n, rng);
        for (double[] s : states) {
            double[] a = new double[NUM_ACTION];
            a[rng.nextInt(NUM_ACTION)] = 1.0;
            double q = rng.nextDouble();
            ai.nodes.add(new FalconNode(s, a, new double[]{q, 1 - q}));
        }
        return states;
    }

    // independent copy of an agent's network (FalconNode's constructor clones the weight arrays)
    static TDFalcon copyOf(TDFalcon proto) {
        TDFalcon ai = newAgent();
        for (FalconNode nd : proto.nodes)
            ai.nodes.add(new FalconNode(nd.weight_inputs, nd.weight_actions, nd.weight_rewards));
        return ai;
    }

    static Set<Integer> allActions() {
        Set<Integer> s = new HashSet<>();
        for (int i = 0; i < NUM_ACTION; ++i) s.add(i);
        return s;
    }

    static long sink = 0;

    // run n decisions on states drawn from `pool`; returns elapsed ns
    static long decisions(TDFalcon ai, List<double[]> pool, int n, Random rng, Set<Integer> feasible) {
        // pre-draw the state sequence and rewards outside the timed region
        double[][] seq = new double[n + 1][];
        double[] rew = new double[n];
        for (int i = 0; i <= n; ++i) seq[i] = pool.get(rng.nextInt(pool.size()));
        for (int i = 0; i < n; ++i) rew[i] = rng.nextDouble() < 0.05 ? 1.0 : 0.0;
        long t0 = System.nanoTime();
        for (int i = 0; i < n; ++i) {
            int a = ai.selectActionId(seq[i], feasible, null);
            int j = ai.learnQ(seq[i], a, seq[i + 1], feasible, rew[i], null);
            sink += a + j;
        }
        return System.nanoTime() - t0;
    }

    public static void main(String[] args) {
        qEpsilon = Double.parseDouble(System.getProperty("eps", "0.005"));
        int reps = Integer.getInteger("reps", 5);
        int[] sizes = {20, 35, 100, 1000, 10000};
        if (args.length > 0) {
            sizes = new int[args.length];
            for (int i = 0; i < args.length; ++i) sizes[i] = Integer.parseInt(args[i]);
        }
        Set<Integer> feasible = allActions();
        Random rng = new Random(12345);

        // JIT warm-up: 20k untimed decisions on a small (35-node) network
        // (20 x 1000, each from a fresh copy so the warm-up network does not keep growing)
        {
            TDFalcon w = newAgent();
            List<double[]> pool = grow(w, 35, rng);
            for (int k = 0; k < 20; ++k) decisions(copyOf(w), pool, 1000, rng, feasible);
        }

        for (int size : sizes) {
            // decisions per repetition / warm-up, scaled so one size stays well under ~30 s
            int n = size <= 1000 ? 1000 : 100;
            int warm = size <= 1000 ? 2000 : 200;
            TDFalcon proto = newAgent();
            List<double[]> pool = grow(proto, size, rng);
            long tStart = System.nanoTime();
            // per-size JIT warm-up on a copy of the grown network (untimed)
            decisions(copyOf(proto), pool, warm, rng, feasible);
            double[] us = new double[reps];
            int before = -1, after = -1;
            StringBuilder afters = new StringBuilder();
            for (int r = 0; r < reps; ++r) {
                // every repetition starts from an identical copy of the grown network, so the
                // node count at the start of each timed region is exactly `size`
                TDFalcon ai = copyOf(proto);
                int b = ai.nodes.size();
                long c0 = competes;
                us[r] = decisions(ai, pool, n, rng, feasible) / 1e3 / n;
                double cpd = (competes - c0) / (double) n;
                int a = ai.nodes.size();
                before = Math.max(before, b);
                after = Math.max(after, a);
                afters.append(r == 0 ? "" : ",").append(a);
                if (diag) afters.append(String.format("(competes/decision=%.2f)", cpd));
            }
            double wall = (System.nanoTime() - tStart) / 1e9;
            double[] sorted = us.clone();
            Arrays.sort(sorted);
            double med = sorted[reps / 2];
            StringBuilder sb = new StringBuilder();
            for (double u : us) sb.append(sb.length() == 0 ? "" : ",").append(String.format("%.1f", u));
            System.out.printf("java nodes=%d before=%d after=%d us/decision=%.1f  [eps=%s reps=%dx%d warm=%d us=%s after=%s wall=%.1fs]%n",
                    size, before, after, med, qEpsilon, reps, n, warm, sb, afters, wall);
        }
        if (sink == 42) System.out.println();
    }
}
