using System;
using System.Collections.Generic;

namespace Comanip.Headset.Protocol
{
    /// <summary>How a topic's messages are kept between two drains.</summary>
    public enum TopicPolicy
    {
        /// <summary>Only the newest message survives (poses, goal, session state): a frame never renders stale data.</summary>
        Latest,

        /// <summary>Every message is kept in order, up to a bound (prompts: a "go" followed by a timer tick in one frame must still raise Go).</summary>
        Queue,
    }

    /// <summary>
    /// Newest-per-topic mailbox between the socket thread and Unity's main thread (NetMQ has no
    /// CONFLATE, and CONFLATE would keep one message for all topics anyway). Thread-safe: the
    /// receiver calls <see cref="Put"/>, the main thread calls <see cref="Drain"/> once per frame.
    /// </summary>
    public sealed class TopicMailbox<T>
    {
        private struct Slot
        {
            public long Order;
            public T Item;
        }

        private readonly object _lock = new object();
        private readonly Dictionary<string, TopicPolicy> _policies;
        private readonly int _queueBound;
        private readonly Dictionary<string, Slot> _latest = new Dictionary<string, Slot>();
        private readonly Dictionary<string, Queue<Slot>> _queues = new Dictionary<string, Queue<Slot>>();
        private readonly Dictionary<string, long> _superseded = new Dictionary<string, long>();
        private long _order;

        /// <param name="policies">Per-topic policy; topics not listed are <see cref="TopicPolicy.Latest"/>.</param>
        /// <param name="queueBound">Most messages a Queue topic holds; the oldest is dropped beyond it.</param>
        public TopicMailbox(IDictionary<string, TopicPolicy> policies = null, int queueBound = 64)
        {
            if (queueBound < 1)
                throw new ArgumentException("queueBound must be >= 1");
            _policies = policies == null ? new Dictionary<string, TopicPolicy>() : new Dictionary<string, TopicPolicy>(policies);
            _queueBound = queueBound;
        }

        public TopicPolicy PolicyOf(string topic)
        {
            TopicPolicy p;
            return _policies.TryGetValue(topic, out p) ? p : TopicPolicy.Latest;
        }

        public void Put(string topic, T item)
        {
            lock (_lock)
            {
                var slot = new Slot { Order = _order++, Item = item };
                if (PolicyOf(topic) == TopicPolicy.Latest)
                {
                    if (_latest.ContainsKey(topic))
                        CountSuperseded(topic);
                    _latest[topic] = slot;
                    return;
                }
                Queue<Slot> q;
                if (!_queues.TryGetValue(topic, out q))
                    _queues[topic] = q = new Queue<Slot>();
                q.Enqueue(slot);
                while (q.Count > _queueBound)
                {
                    q.Dequeue();
                    CountSuperseded(topic);
                }
            }
        }

        private void CountSuperseded(string topic)
        {
            long n;
            _superseded.TryGetValue(topic, out n);
            _superseded[topic] = n + 1;
        }

        /// <summary>Everything kept since the last drain, in arrival order; empties the mailbox.</summary>
        public List<T> Drain()
        {
            var slots = new List<Slot>();
            lock (_lock)
            {
                slots.AddRange(_latest.Values);
                _latest.Clear();
                foreach (var q in _queues.Values)
                {
                    slots.AddRange(q);
                    q.Clear();
                }
            }
            slots.Sort((a, b) => a.Order.CompareTo(b.Order));
            var items = new List<T>(slots.Count);
            foreach (var s in slots)
                items.Add(s.Item);
            return items;
        }

        /// <summary>Messages of a topic that were replaced (Latest) or dropped over the bound (Queue) before a drain.</summary>
        public long Superseded(string topic)
        {
            lock (_lock)
            {
                long n;
                return _superseded.TryGetValue(topic, out n) ? n : 0;
            }
        }
    }
}
