using System;
using System.Collections.Generic;
using System.Diagnostics;

namespace Comanip.Headset.Protocol
{
    /// <summary>A monotonic clock in ns from Stopwatch (never the float Time.realtimeSinceStartup).</summary>
    public static class MonotonicClock
    {
        public static long NowNs()
        {
            long ticks = Stopwatch.GetTimestamp();
            long freq = Stopwatch.Frequency;
            // split to stay exact: ticks * 1e9 overflows long after ~9 s at a 1 GHz tick rate.
            return (ticks / freq) * 1000000000L + (ticks % freq) * 1000000000L / freq;
        }
    }

    /// <summary>One NTP-style sample: offset = answerer clock - pinger clock, and round-trip delay.</summary>
    public struct ClockSample
    {
        public long OffsetNs;
        public long DelayNs;

        public ClockSample(long offsetNs, long delayNs)
        {
            OffsetNs = offsetNs;
            DelayNs = delayNs;
        }
    }

    /// <summary>The estimate of a burst: its minimum-delay sample.</summary>
    public struct ClockEstimate
    {
        public long OffsetNs;
        public long DelayNs;
        public int Samples;

        public ClockEstimate(long offsetNs, long delayNs, int samples)
        {
            OffsetNs = offsetNs;
            DelayNs = delayNs;
            Samples = samples;
        }
    }

    /// <summary>
    /// RFC 5905 section 8 arithmetic, the C# twin of protocols/clock.py. t1: pinger sends,
    /// t2: answerer receives, t3: answerer sends, t4: pinger receives.
    /// </summary>
    public static class ClockMath
    {
        public static ClockSample Sample(long t1Ns, long t2Ns, long t3Ns, long t4Ns)
        {
            long sum = (t2Ns - t1Ns) + (t3Ns - t4Ns);
            long offset = FloorDiv2(sum);
            long delay = (t4Ns - t1Ns) - (t3Ns - t2Ns);
            return new ClockSample(offset, Math.Max(0, delay));
        }

        /// <summary>Python's // rounds toward minus infinity; C#'s / toward zero. Match Python.</summary>
        private static long FloorDiv2(long v)
        {
            return v >= 0 ? v / 2 : -((-v + 1) / 2);
        }

        /// <summary>Minimum-delay sample: queueing only adds delay, and its asymmetry is what biases the offset.</summary>
        public static ClockEstimate Best(IList<ClockSample> samples)
        {
            if (samples.Count == 0)
                throw new ArgumentException("no clock samples");
            ClockSample best = samples[0];
            foreach (var s in samples)
                if (s.DelayNs < best.DelayNs)
                    best = s;
            return new ClockEstimate(best.OffsetNs, best.DelayNs, samples.Count);
        }

        /// <summary>A peer timestamp on our clock, given offset = peer - local.</summary>
        public static long ToLocalNs(long peerNs, long offsetNs)
        {
            return peerNs - offsetNs;
        }
    }

    /// <summary>
    /// One burst of clock pings with their answers: collects samples by ping id and yields the
    /// min-delay estimate. Pure: the caller sends the pings and passes the times in.
    /// </summary>
    public sealed class ClockBurst
    {
        private readonly Dictionary<long, long> _outstanding = new Dictionary<long, long>();
        private readonly List<ClockSample> _samples = new List<ClockSample>();

        public int Size { get; private set; }
        public int Sent { get; private set; }

        public ClockBurst(int size)
        {
            if (size < 1)
                throw new ArgumentException("a burst needs at least one ping");
            Size = size;
        }

        public IList<ClockSample> Samples
        {
            get { return _samples.AsReadOnly(); }
        }

        /// <summary>True once every ping was sent and none is still waiting for its answer.</summary>
        public bool Done
        {
            get { return Sent >= Size && _outstanding.Count == 0; }
        }

        public bool WantsPing
        {
            get { return Sent < Size; }
        }

        public void PingSent(long pingId, long t1Ns)
        {
            _outstanding[pingId] = t1Ns;
            Sent++;
        }

        /// <summary>Record an answer; false if the ping id is not outstanding (stale or duplicate).</summary>
        public bool PongReceived(long pingId, long t1Ns, long t2Ns, long t3Ns, long t4Ns)
        {
            long sentT1;
            if (!_outstanding.TryGetValue(pingId, out sentT1) || sentT1 != t1Ns)
                return false;
            _outstanding.Remove(pingId);
            _samples.Add(ClockMath.Sample(t1Ns, t2Ns, t3Ns, t4Ns));
            return true;
        }

        /// <summary>Give up on pings older than <paramref name="timeoutNs"/> (a lost pong must not stall the burst).</summary>
        public void Expire(long nowNs, long timeoutNs)
        {
            var stale = new List<long>();
            foreach (var kv in _outstanding)
                if (nowNs - kv.Value > timeoutNs)
                    stale.Add(kv.Key);
            foreach (var id in stale)
                _outstanding.Remove(id);
        }

        /// <summary>The min-delay estimate, or null when no ping was answered.</summary>
        public ClockEstimate? Estimate()
        {
            if (_samples.Count == 0)
                return null;
            return ClockMath.Best(_samples);
        }
    }
}
