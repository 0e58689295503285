using System;
using System.Collections.Generic;

namespace Comanip.Headset.Protocol
{
    /// <summary>
    /// Collects point pairs for the frame alignment: the same physical point (e.g. a controller
    /// touching one of the CMO's tracked corners) in the tracking (VIVE) world and in the
    /// headset's own tracking space. The server fits headset &lt;- tracking (Kabsch) and answers
    /// alignment_result; <see cref="TrackingRootPose"/> turns that into the Unity pose of the
    /// object that parents the goal and live CMOs.
    /// </summary>
    public sealed class AlignmentCollector
    {
        public const int MinPairs = 3;
        public const int MaxPairs = 64;

        private readonly List<AlignmentPointsMsg.PairsItem> _pairs = new List<AlignmentPointsMsg.PairsItem>();

        public int Count
        {
            get { return _pairs.Count; }
        }

        /// <summary>A pair: tracking point in the protocol frame, headset point as Unity gives it (left-handed, y up).</summary>
        public void Add(Vec3d trackingProtocol, Vec3d headsetUnity)
        {
            if (_pairs.Count >= MaxPairs)
                throw new InvalidOperationException("at most " + MaxPairs + " alignment pairs");
            Vec3d h = ProtocolFrames.PositionFromUnity(headsetUnity);
            _pairs.Add(new AlignmentPointsMsg.PairsItem
            {
                Tracking = new Vector3Msg { X = trackingProtocol.X, Y = trackingProtocol.Y, Z = trackingProtocol.Z },
                Headset = new Vector3Msg { X = h.X, Y = h.Y, Z = h.Z },
            });
        }

        /// <summary>A pair whose tracking point is a point fixed on the CMO (offset in the CMO's own frame, protocol axes), at its current tracked pose.</summary>
        public void AddCmoPoint(PoseInFrameMsg cmoPose, Vec3d offsetOnCmo, Vec3d headsetUnity)
        {
            Add(ProtocolFrames.FromMsg(cmoPose.Pose).TransformPoint(offsetOnCmo), headsetUnity);
        }

        public void Clear()
        {
            _pairs.Clear();
        }

        /// <summary>The alignment_points payload; at least three pairs are needed for a rigid fit.</summary>
        public AlignmentPointsMsg Build()
        {
            if (_pairs.Count < MinPairs)
                throw new InvalidOperationException("need at least " + MinPairs + " alignment pairs, have " + _pairs.Count);
            return new AlignmentPointsMsg { Pairs = new List<AlignmentPointsMsg.PairsItem>(_pairs) };
        }

        /// <summary>The Unity pose of the tracking world inside the headset's space, from an accepted fit.</summary>
        public static Pose3d TrackingRootPose(AlignmentResultMsg result)
        {
            if (!result.Ok)
                throw new InvalidOperationException("alignment was refused: " + result.Reason);
            var q = result.Rotation;
            var t = result.Translation;
            return ProtocolFrames.PoseToUnity(new Pose3d(new Vec3d(t.X, t.Y, t.Z), new Quatd(q.X, q.Y, q.Z, q.W)));
        }

        /// <summary>CMO corner offsets (protocol axes, from its centre) for a length x width top.</summary>
        public static Vec3d[] CmoCorners(double lengthM, double widthM)
        {
            double a = lengthM / 2, b = widthM / 2;
            return new[] { new Vec3d(a, b, 0), new Vec3d(a, -b, 0), new Vec3d(-a, -b, 0), new Vec3d(-a, b, 0) };
        }
    }
}
